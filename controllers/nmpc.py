"""Paper III eq. (13): the NMPC of the extrusion process level, solved off line (CasADi: SQP or IPOPT).

State ``X = [dV_r, F_r]`` (``dV_r = V_r - V_ref`` in mm/s, the force in N), input ``V_c`` (V):

    dV_r' = -dV_r / tau_r - V_ref / tau_r + (K_r / tau_r) V_c        (eq. 11, V_ref held, friction in d)
    F_r'  = G0(F_r) (dV_r + V_ref - V_a0(F_r)) + d_hat                (eq. 4 / 12)

    min  sum_{j=1..N} [ q_dV dV_j^2 + q_dF (F_j - F_ref)^2 + R V_c,j-1^2 ] dt
    s.t. |V_c| <= 10 V, V_c held after the control horizon

with ``N = 10`` prediction steps of ``dt_s`` and ``M = 5`` control moves (Paper III), each step
integrated by RK4 (``substeps`` per step). The emphasis is eq. (14):
``q_dV = q_dV_max (1 - q_dF / q_dF_max)``, ``q_dF`` in ``[0, q_dF_max]``: full force emphasis at
``q_dF = q_dF_max`` (``q_dV = 0``), full velocity emphasis at ``q_dF = 0``.

Units of the weights: ``q_dV`` per (mm/s)^2 s, ``q_dF`` per N^2 s, ``R`` per V^2 s (the cost is a
time integral). Paper III's values (2e6, 10 with R = 1) were for its own, unstated units and
loop; docs/paper3-offline.md says how they are re-derived here.

The bulk velocity's ``max(0, .)`` is kept exact (``fmax``): the solver meets its kink only where
the force crosses the paste's zero-flow force, and the cross-check below holds there too.

The solver (``solver``): CasADi's exact-Hessian SQP method with its active-set QP solver qrqp
(default), or IPOPT. Measured on 200 random points of the explicit MPC's domain, both emphases, cold
starts: SQP 2.5-5 ms against IPOPT's 52-59 ms per solve on the same loaded VM (10-20x), the first
moves equal within 1e-7 V; both are checked against SLSQP (tests/unit/test_paper3_nmpc.py).

:func:`solve_reference` is a second, independent method (scipy SLSQP on the same discretisation,
numpy only) for checking the solver's answers on a sample of points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hilconf import SettingsError, setting

from .extrusion import ExtrusionModel

#: The NMPC's inputs, in this order (the explicit MPC's inputs too).
INPUTS = ("dV_r_mm_s", "F_r_N", "V_ref_mm_s", "F_ref_N", "d_hat_N_s")


@dataclass(frozen=True)
class NmpcSettings:
    """The NMPC of eq. (13): horizons, step, bounds and weights."""

    prediction_steps: int = setting(10, minval=1, maxval=200, doc="N, Paper III: 10")
    control_steps: int = setting(5, minval=1, maxval=200, doc="M <= N, Paper III: 5")
    dt_s: float = setting(0.001, unit="s", above=0.0, maxval=1.0, doc="prediction step (default: the rig's period)")
    substeps: int = setting(2, minval=1, maxval=50, doc="RK4 steps per prediction step")
    u_max_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="input bound, |V_c| <= u_max_V")
    # re-derived by Paper III's procedure through the gateway on fef-virtual (hil build weights, docs/paper3-offline.md):
    # the paper's 2e6 and 10 were for its own units and loop
    q_dV_max: float = setting(1780.0, unit="1/((mm/s)^2 s)", minval=0.0, maxval=1e12, doc="full velocity emphasis weight")
    q_dF_max: float = setting(0.3, unit="1/(N^2 s)", minval=0.0, maxval=1e12, doc="full force emphasis weight")
    R: float = setting(1.0, unit="1/(V^2 s)", above=0.0, maxval=1e6, doc="input weight (Paper III: 1)")
    solver: str = setting("sqp", choices=("sqp", "ipopt"),
                          doc="sqp: CasADi's SQP method with its qrqp QP solver (10-20x faster here, the same "
                              "optimum); ipopt: IPOPT (interior point)")

    def __post_init__(self):
        if self.control_steps > self.prediction_steps:
            raise SettingsError("control_steps", f"{self.control_steps} is above prediction_steps = {self.prediction_steps}")

    def weights(self, q_dF: float) -> tuple[float, float]:
        """Eq. (14): (q_dV, q_dF) for a force weight in [0, q_dF_max]."""
        if not 0.0 <= q_dF <= self.q_dF_max:
            raise ValueError(f"q_dF = {q_dF} is outside [0, q_dF_max = {self.q_dF_max}]")
        frac = q_dF / self.q_dF_max if self.q_dF_max > 0 else 0.0
        return self.q_dV_max * (1.0 - frac), q_dF


def _rhs(m: ExtrusionModel, x0, x1, V_ref, d_hat, u, fmax):
    """Eq. (12)'s right-hand side; ``fmax`` is casadi.fmax or numpy.maximum."""
    A = m.A_p_mm2
    G = (x1 - m.F_fp_N + A * m.p_atm_MPa) ** 2 / (A * m.p0_MPa * m.l0_mm)
    Va = fmax(0.0, (m.slope_um_s_per_N * x1 + m.offset_um_s) * 1e-3)
    tau = m.tau_r_s
    return (-x0 - V_ref + m.K_r_mm_s_per_V * u) / tau, G * (x0 + V_ref - Va) + d_hat


def rk4_step(m: ExtrusionModel, h: float, x0, x1, V_ref, d_hat, u, fmax=np.maximum):
    """One RK4 step of ``h`` s of eq. (12) from ``(dV_r, F_r)``; the new pair."""
    k1 = _rhs(m, x0, x1, V_ref, d_hat, u, fmax)
    k2 = _rhs(m, x0 + 0.5 * h * k1[0], x1 + 0.5 * h * k1[1], V_ref, d_hat, u, fmax)
    k3 = _rhs(m, x0 + 0.5 * h * k2[0], x1 + 0.5 * h * k2[1], V_ref, d_hat, u, fmax)
    k4 = _rhs(m, x0 + h * k3[0], x1 + h * k3[1], V_ref, d_hat, u, fmax)
    return (x0 + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
            x1 + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))


def _cost_terms(m, s: NmpcSettings, p, u_moves, fmax):
    """Rollout of the cost over the horizon (works on casadi symbols and on numpy floats)."""
    dV, F, V_ref, F_ref, d_hat, q_dV, q_dF = p
    h = s.dt_s / s.substeps
    J = 0.0
    x0, x1 = dV, F
    for j in range(s.prediction_steps):
        u = u_moves[min(j, s.control_steps - 1)]
        for _ in range(s.substeps):
            x0, x1 = rk4_step(m, h, x0, x1, V_ref, d_hat, u, fmax)
        J = J + (q_dV * x0 * x0 + q_dF * (x1 - F_ref) ** 2 + s.R * u * u) * s.dt_s
    return J


class Nmpc:
    """One NMPC problem, built once (CasADi: SQP with qrqp, or IPOPT); :meth:`solve` per point,
    warm-started from the previous solution unless told otherwise."""

    def __init__(self, model: ExtrusionModel, settings: NmpcSettings | None = None, tol: float = 1e-10):
        import casadi as ca           # off line only: never imported on the loop's path

        self.model = model
        self.s = s = settings or NmpcSettings()
        u = ca.SX.sym("u", s.control_steps)
        p = ca.SX.sym("p", 7)             # dV, F, V_ref, F_ref, d_hat, q_dV, q_dF
        J = _cost_terms(model, s, [p[i] for i in range(7)], [u[i] for i in range(s.control_steps)], ca.fmax)
        if s.solver == "ipopt":
            opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": tol,
                    "ipopt.acceptable_tol": tol * 100, "ipopt.max_iter": 500, "ipopt.mu_strategy": "adaptive"}
        else:       # exact-Hessian SQP; each QP (5 variables, box bounds) by CasADi's active-set qrqp
            opts = {"qpsol": "qrqp", "hessian_approximation": "exact", "tol_pr": tol, "tol_du": tol, "max_iter": 100,
                    "print_time": False, "print_header": False, "print_iteration": False, "print_status": False,
                    "error_on_fail": False,
                    "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                      "error_on_fail": False}}
        self._solver = ca.nlpsol("nmpc", s.solver if s.solver == "ipopt" else "sqpmethod", {"x": u, "p": p, "f": J}, opts)
        self._cost = ca.Function("J", [u, p], [J])
        self._lb = [-s.u_max_V] * s.control_steps
        self._ub = [s.u_max_V] * s.control_steps
        self._warm = np.zeros(s.control_steps)
        self.failures = 0
        self.solves = 0

    def params(self, dV_r_mm_s: float, F_r_N: float, V_ref_mm_s: float, F_ref_N: float, d_hat_N_s: float,
               q_dF: float) -> list[float]:
        q_dV, q_dF = self.s.weights(q_dF)
        return [dV_r_mm_s, F_r_N, V_ref_mm_s, F_ref_N, d_hat_N_s, q_dV, q_dF]

    def solve(self, dV_r_mm_s: float, F_r_N: float, V_ref_mm_s: float, F_ref_N: float, d_hat_N_s: float,
              q_dF: float, warm: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """The optimal control moves (V) and whether the solver reported success. A failed solve is
        counted (``failures``), never hidden."""
        p = self.params(dV_r_mm_s, F_r_N, V_ref_mm_s, F_ref_N, d_hat_N_s, q_dF)
        x0 = self._warm if warm is None else warm
        sol = self._solver(x0=x0, p=p, lbx=self._lb, ubx=self._ub)
        ok = bool(self._solver.stats()["success"])
        u = np.asarray(sol["x"]).ravel()
        self.solves += 1
        if not ok:
            self.failures += 1
        else:
            self._warm = np.concatenate([u[1:], u[-1:]])      # shifted: the next sample's guess
        return u, ok

    def cost(self, u: np.ndarray, params: list[float]) -> float:
        return float(self._cost(u, params))


def solve_reference(model: ExtrusionModel, s: NmpcSettings, params: list[float], starts: int = 6,
                    seed: int = 0) -> tuple[np.ndarray, float]:
    """The same problem by scipy SLSQP from several starts (the best one): an independent check."""
    from scipy.optimize import minimize

    def J(u):
        return _cost_terms(model, s, params, list(u), np.maximum)

    rng = np.random.default_rng(seed)
    x_starts = [np.zeros(s.control_steps), np.full(s.control_steps, s.u_max_V), np.full(s.control_steps, -s.u_max_V)]
    x_starts += [rng.uniform(-s.u_max_V, s.u_max_V, s.control_steps) for _ in range(max(0, starts - 3))]
    scale = max(1e-12, float(J(np.zeros(s.control_steps))))
    best = None
    for x0 in x_starts:
        r = minimize(lambda u: J(u) / scale, x0, method="SLSQP", bounds=[(-s.u_max_V, s.u_max_V)] * s.control_steps,
                     options={"ftol": 1e-15, "maxiter": 1000})
        if best is None or r.fun < best.fun:
            best = r
    return np.asarray(best.x), float(best.fun * scale)


