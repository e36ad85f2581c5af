"""The Internal-Model-Principle error-space model of a feed-drive axis (Paper I, eq. 3-13) and the
optimal gains of the hierarchical controller (eq. 15-24).

Per axis, ``tau x'' + x' = K u`` sampled with a zero-order hold at T has
``G(z) = (b1' z + b2') / ((z - 1)(z - p))``, ``p = exp(-T/tau)``,
``b1' = K tau (T/tau - 1 + p)``, ``b2' = K tau (1 - p - (T/tau) p)``. Multiplied by (z-1)/(z-1)
(the IMP: constant disturbances such as friction are rejected, ramps tracked):

    a1 = -(2 + p)     a2 = 1 + 2p     a3 = -p
    b1 = b1'          b2 = b2' - b1'  b3 = -b2'

(the printed eq. (5) of Paper I / eq. (4) of Paper II carry stray ``z`` factors and lost signs; these
are the corrected coefficients of REFERENCE.md, re-derived here and checked by a test against the
exact discretisation). The error state per axis is ``[e(k-2), e(k-1), e(k)]``, ``e = r - x``:

    e(k) = A_e e(k-1) + B_e mu(k-1),   A_e = [[0,1,0],[0,0,1],[-a3,-a2,-a1]],  B_e = [0,0,1]^T
    mu(k) = r(k+1) + a1 r(k) + a2 r(k-1) + a3 r(k-2) - b1 u(k) - b2 u(k-1) - b3 u(k-2)

The hierarchical controller minimises ``sum (C x_b)' q (C x_b) + u_b' R_b u_b + x_b' Q_b x_b`` with
``C = [0 0 c_x 0 0 c_y]`` the contour-error aggregation; the steady-state Riccati solution gives
``u_b = -K_b x_b`` (eq. 23-24).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are


@dataclass(frozen=True)
class AxisModel:
    tau_s: float
    K: float
    T: float = 1e-3

    @property
    def p(self) -> float:
        return math.exp(-self.T / self.tau_s)

    @property
    def zoh(self) -> tuple[float, float]:
        """(b1', b2') of the zero-order-hold transfer function (before the IMP factor)."""
        p, r = self.p, self.T / self.tau_s
        return self.K * self.tau_s * (r - 1 + p), self.K * self.tau_s * (1 - p - r * p)

    @property
    def a(self) -> tuple[float, float, float]:
        p = self.p
        return -(2 + p), 1 + 2 * p, -p

    @property
    def b(self) -> tuple[float, float, float]:
        b1p, b2p = self.zoh
        return b1p, b2p - b1p, -b2p

    def A_e(self) -> np.ndarray:
        a1, a2, a3 = self.a
        return np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-a3, -a2, -a1]])


@dataclass(frozen=True)
class Weights:
    q: float          # contour-error weight
    q_b: float        # axial error-state weight (Q_b = q_b I6)
    r_b: float = 8.0  # control weight (R_b = r_b I2), Paper I


def bottom_level(x: AxisModel, y: AxisModel) -> tuple[np.ndarray, np.ndarray]:
    A = np.zeros((6, 6))
    A[:3, :3] = x.A_e()
    A[3:, 3:] = y.A_e()
    B = np.zeros((6, 2))
    B[2, 0] = 1.0
    B[5, 1] = 1.0
    return A, B


#: How ``(c_x, c_y)`` enter the aggregation row ``C(k)`` over ``x_b = [e_x(k-2), e_x(k-1), e_x(k), e_y(k-2), ...]``:
#: ``contour``: ``[0 0 c_x 0 0 c_y]``, the contour error of Paper I (eq. 26-28);
#: ``force``: ``[0 -c_x c_x 0 -c_y c_y]``, the machining-force error of Paper II (eq. 23-24), which
#: weighs the change of each axis error over one sample (the axis feed error).
AGGREGATION_FORMS = ("contour", "force")


def contour_row(c_x: float, c_y: float, form: str = "contour") -> np.ndarray:
    C = np.zeros((1, 6))
    C[0, 2], C[0, 5] = c_x, c_y
    if form == "force":
        C[0, 1], C[0, 4] = -c_x, -c_y
    elif form != "contour":
        raise ValueError(f"aggregation form {form!r} is not one of {AGGREGATION_FORMS}")
    return C


def exact_gain(A: np.ndarray, B: np.ndarray, w: Weights, c_x: float, c_y: float, form: str = "contour") -> np.ndarray:
    """K_b (2x6) from the steady-state Riccati solution for ``C' q C + Q_b``, ``R_b`` (eq. 22-24 of
    Paper I, eq. 33-35 of Paper II); ``form`` says how c_x, c_y enter ``C`` (:data:`AGGREGATION_FORMS`)."""
    C = contour_row(c_x, c_y, form)
    Q = w.q * (C.T @ C) + w.q_b * np.eye(6)
    R = w.r_b * np.eye(2)
    try:
        P = solve_discrete_are(A, B, Q, R)
    except (ValueError, np.linalg.LinAlgError):
        # a handful of Paper II's nodes (q c^2 ~ 1e7 against q_b = 1e-3) defeat the balanced QZ
        # reordering; without balancing they solve (the gain is checked by the table's accuracy test)
        P = solve_discrete_are(A, B, Q, R, balanced=False)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


class PositionPredictor:
    """Fills in an axis position the gateway could not measure this sample, from the axis model.

    The sample says how old each value is (``Sample.age``): a value of age ``n`` was measured at
    ``k - n`` (its answer was late or lost on the bus). Feeding such a value to the IMP law as if
    it were ``x(k)`` looks like a jump of ``n`` samples of travel (8 um per sample at 8 mm/s),
    which the stiff gain answers with a saturated kick. Instead, ``x(k - n)`` replaces what was used
    for that sample and the ZOH model ``x(j) = (1 + p) x(j-1) - p x(j-2) + b1' u(j-1) + b2' u(j-2)``
    (no friction) carries it forward with the volts the DACs actually held. Up to ``MAX_AGE``
    samples; an older value is used as it is (the safety supervisor's stale-sensor rule is the
    limit there). Positions in mm, volts in V.
    """

    MAX_AGE = 3

    def __init__(self, model: AxisModel):
        self.p = model.p
        self.b1, self.b2 = model.zoh
        self.x = [0.0] * (self.MAX_AGE + 2)   # positions used at k-1, k-2, ...
        self.u = [0.0] * (self.MAX_AGE + 2)   # volts applied over k-1, k-2, ...
        self.predicted = 0                    # samples whose position was predicted

    def reset(self, x0: float, u0: float = 0.0) -> None:
        """At rest at ``x0`` mm with ``u0`` V held."""
        self.x = [x0] * len(self.x)
        self.u = [u0] * len(self.u)
        self.predicted = 0

    def position(self, value: float, age: int | None, u_prev: float) -> float:
        """``value`` (mm) measured ``age`` samples ago; ``u_prev`` the volts held over the last
        period. Returns the position to use for this sample, and remembers it."""
        u = self.u
        u.insert(0, u_prev)
        u.pop()
        x = self.x
        if age is None or age <= 0 or age > self.MAX_AGE:
            xk = value
        else:
            # x[i] is the position used at k-1-i; the measured one replaces x(k-age) = x[age-1]
            x[age - 1] = value
            p, b1, b2 = self.p, self.b1, self.b2
            for i in range(age - 2, -1, -1):       # x(k-age+1) .. x(k-1), then x(k)
                x[i] = (1 + p) * x[i + 1] - p * x[i + 2] + b1 * u[i + 1] + b2 * u[i + 2]
            xk = (1 + p) * x[0] - p * x[1] + b1 * u[0] + b2 * u[1]
            self.predicted += 1
        x.insert(0, xk)
        x.pop()
        return xk


# --------------------------------------------------------------------------- the smooth voltage law
#: The voltage laws of the error-space controllers: ``paper`` is eq. (25)/(36) as printed, the
#: optimal virtual input ``mu`` turned into volts through the inverse of the axis's sampled
#: numerator ``b1' + b2' z^-1``, whose zero near ``z = -0.97`` it cancels (the command then carries a
#: mode alternating at the sampling rate, excited by every encoder count); ``smooth`` keeps the
#: zero in the model (:class:`SmoothLaw`).
VOLTAGE_LAWS = ("paper", "smooth")


@dataclass(frozen=True)
class SmoothLaw:
    """The error-space law that does not cancel the sampling zero (docs/paper1.md, "The smooth law").

    Per axis the state is ``z = [e(k-2), e(k-1), e(k), du(k-1)]`` and the input the step of the
    volts ``du(k) = u(k) - u(k-1)``: the IMP error model ``e(k+1) = -a1 e(k) - a2 e(k-1) - a3 e(k-2)
    - b1' du(k) - b2' du(k-1)`` (the same as eq. 13, the numerator written out, so the zero is a
    property of the model the LQR sees, not a factor it divides by). The cost is the paper's
    ``q (C e)^2 + q_b |e|^2`` and ``r_b * smoothing * ((b1' + b2') du)^2`` per axis: the paper's r_b
    on what a held volt step adds to the travel per sample (``(b1' + b2') du = K T (1 - p) du``, mm),
    times ``smoothing``. At ``smoothing = 1`` this is the paper's cost at low frequency (there
    ``mu = (b1' + b2') du``); unlike the paper's ``r_b mu^2`` it does not vanish at the sampling
    rate's half, where ``mu = (b1' - b2') du`` is 1.7 % of it and the paper's law chatters. A steady-state
    Kalman filter (:func:`observer_gain`) estimates ``z`` from the quantised error, with the
    encoder's quantisation as measurement noise (``res^2 / 12``) and ``process_ratio`` times that as
    the noise of the model's error row (so the gain depends on the ratio only, not on ``res``). The reference enters through a zero-phase (ZPETC, Tomizuka 1987)
    feed-forward that needs one sample more of the known path and does not invert the zero either.
    """

    smoothing: float = 8.0
    process_ratio: float = 1e-6

    def __post_init__(self):
        for name in ("smoothing", "process_ratio"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"smooth law {name} = {v}: must be a finite number > 0")


def smooth_axis(m: AxisModel) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of one axis's smooth-law state ``[e(k-2), e(k-1), e(k), du(k-1)]``, input ``du(k)`` (V)."""
    a1, a2, a3 = m.a
    b1p, b2p = m.zoh
    A = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-a3, -a2, -a1, -b2p], [0.0, 0.0, 0.0, 0.0]])
    B = np.array([[0.0], [0.0], [-b1p], [1.0]])
    return A, B


def smooth_gain(x: AxisModel, y: AxisModel, w: Weights, law: SmoothLaw, c_x: float, c_y: float,
                form: str = "contour") -> np.ndarray:
    """K (2x8) of the smooth law, ``du = -K [z_x, z_y]``, for the aggregation ``(c_x, c_y)``."""
    Ax, Bx = smooth_axis(x)
    Ay, By = smooth_axis(y)
    A = np.zeros((8, 8))
    A[:4, :4], A[4:, 4:] = Ax, Ay
    B = np.zeros((8, 2))
    B[:4, 0], B[4:, 1] = Bx[:, 0], By[:, 0]
    C6 = contour_row(c_x, c_y, form)[0]
    C = np.zeros((1, 8))
    C[0, :3], C[0, 4:7] = C6[:3], C6[3:]
    e_states = np.diag([1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    Q = w.q * (C.T @ C) + w.q_b * e_states
    R = w.r_b * law.smoothing * np.diag([sum(x.zoh) ** 2, sum(y.zoh) ** 2])
    try:
        P = solve_discrete_are(A, B, Q, R)
    except (ValueError, np.linalg.LinAlgError):
        P = solve_discrete_are(A, B, Q, R, balanced=False)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def observer_gain(m: AxisModel, law: SmoothLaw, resolution_mm: float) -> np.ndarray:
    """The steady-state Kalman gain (4,) of one axis's smooth-law state from its measured error."""
    A, _ = smooth_axis(m)
    H = np.array([[0.0, 0.0, 1.0, 0.0]])
    V = resolution_mm ** 2 / 12.0
    W = np.diag([0.0, 0.0, law.process_ratio * V, 0.0]) + 1e-6 * V * law.process_ratio * np.eye(4)
    S = solve_discrete_are(A.T, H.T, W, np.array([[V]]))
    return (S @ H.T / (H @ S @ H.T + V)[0, 0])[:, 0]


def zpetc_steps(r: np.ndarray, m: AxisModel) -> tuple[np.ndarray, np.ndarray]:
    """The feed-forward volt steps ``du_ff(k)`` (V) of a sampled reference ``r`` (mm), one per
    sample, and what they leave of ``d(k)`` in the error model (mm): ``d(k) - b1' du_ff(k) - b2' du_ff(k-1)``.

    ``d(k) = r(k+1) + a1 r(k) + a2 r(k-1) + a3 r(k-2)`` is what the reference asks of the IMP model
    (0 on a constant feed); the exact inverse ``b1' du(k) + b2' du(k-1) = d(k)`` would divide by the
    zero, so ZPETC's ``du(k) = (b2' d(k+1) + b1' d(k)) / (b1' + b2')^2`` is used: the axis then
    follows ``[b1'b2' r(k+1) + (b1'^2 + b2'^2) r(k) + b1'b2' r(k-1)] / (b1'+b2')^2``, which is ``r``
    itself on lines and arcs to within a sample's curvature. Before the start and after the end
    the reference holds; the steps sum to the volts the final feed needs."""
    a1, a2, a3 = m.a
    b1p, b2p = m.zoh
    rp = np.concatenate([[r[0]] * 3, r, [r[-1]] * 2])
    d = rp[3:] + a1 * rp[2:-1] + a2 * rp[1:-2] + a3 * rp[:-3]        # d(k), k = -1 .. n
    du = (b2p * d[1:] + b1p * d[:-1]) / (b1p + b2p) ** 2             # du(k), k = -1 .. n-1
    du[1] += du[0]          # the step ZPETC asks one sample before the start is given at the start
    du = du[1:]
    res = d[1:-1] - b1p * du - b2p * np.concatenate([[0.0], du[:-1]])
    return du, res


#: the reference's speed below which it is at rest for the friction feed-forward, mm/s
REST_MM_S = 1e-3


def coulomb_steps(r: np.ndarray, level_V: float, T: float) -> np.ndarray:
    """The volt steps (V) that feed a Coulomb friction of ``level_V`` (its level over the axis gain,
    ``Fc / K``) forward: ``level_V * sign(r(k+1) - r(k))`` held over each sample, 0 where the
    reference rests, as steps ``u(k) - u(k-1)``. A friction a lab identified (``hil identify cnc``),
    not the plant's: it cancels the step of the friction where the axis reverses, which the IMP
    otherwise rejects only as fast as the observer sees it."""
    v = np.diff(np.concatenate([r, [r[-1]]])) / T
    u = level_V * np.where(np.abs(v) > REST_MM_S, np.sign(v), 0.0)
    return np.diff(np.concatenate([[0.0], u]))
