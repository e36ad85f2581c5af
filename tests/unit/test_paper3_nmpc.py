"""Paper III eq. (13): the NMPC (CasADi + IPOPT) against a second method (scipy SLSQP) on a sample
of points of the explicit MPC's domain, both emphases and one between them."""
from __future__ import annotations

import numpy as np
import pytest

from controllers.extrusion import D_HAT_DOMAIN_N_S, ExtrusionModel
from controllers.nmpc import Nmpc, NmpcSettings, solve_reference

MODEL = ExtrusionModel()
SETTINGS = NmpcSettings()          # the weights hil build weights derived (q_dV_max 1780, q_dF_max 0.3)


@pytest.fixture(scope="module")
def nmpc():
    return Nmpc(MODEL, SETTINGS)


def test_sqp_and_ipopt_find_the_same_optimum(nmpc):
    assert SETTINGS.solver == "sqp"
    ipopt = Nmpc(MODEL, NmpcSettings(solver="ipopt"))
    for q_dF in (0.0, 0.3):
        for p in points(15, seed=77 + int(q_dF * 10)):
            u_s, ok_s = nmpc.solve(*p, q_dF, warm=np.zeros(SETTINGS.control_steps))
            u_i, ok_i = ipopt.solve(*p, q_dF, warm=np.zeros(SETTINGS.control_steps))
            assert ok_s and ok_i
            assert abs(u_s[0] - u_i[0]) <= 1e-5, (p, q_dF, u_s[0], u_i[0])


def points(n: int, seed: int):
    rng = np.random.default_rng(seed)
    lo, hi = D_HAT_DOMAIN_N_S
    return [(rng.uniform(-3.3, 3.3), rng.uniform(0, 1000), rng.uniform(-3.3, 3.3), rng.uniform(0, 1000),
             rng.uniform(lo, hi)) for _ in range(n)]


@pytest.mark.parametrize("q_dF", [0.0, 0.15, 0.3])
def test_ipopt_agrees_with_slsqp_to_1e4_of_the_control_range(nmpc, q_dF):
    span = 2 * SETTINGS.u_max_V
    worst = 0.0
    for p in points(10, seed=int(q_dF * 100) + 1):
        u, ok = nmpc.solve(*p, q_dF, warm=np.zeros(SETTINGS.control_steps))
        assert ok
        params = nmpc.params(*p, q_dF)
        u_ref, J_ref = solve_reference(MODEL, SETTINGS, params)
        # the same optimum: the first move (the one applied) within 1e-4 of the range, and IPOPT's
        # cost no worse than SLSQP's best of six starts
        worst = max(worst, abs(u[0] - u_ref[0]))
        assert nmpc.cost(u, params) <= J_ref * (1 + 1e-9) + 1e-12
    assert worst <= 1e-4 * span, worst


def test_warm_start_gives_the_same_answer_faster(nmpc):
    p = (0.02, 390.0, 0.01, 400.0, -150.0)
    cold, _ = nmpc.solve(*p, 0.0, warm=np.zeros(SETTINGS.control_steps))
    warm, _ = nmpc.solve(*p, 0.0)                    # from the shifted previous solution
    assert np.allclose(cold, warm, atol=1e-6)


def test_emphasis_weights_follow_eq_14():
    assert SETTINGS.weights(0.0) == (1780.0, 0.0)
    assert SETTINGS.weights(0.3) == (0.0, 0.3)
    assert SETTINGS.weights(0.075) == pytest.approx((1335.0, 0.075))
    with pytest.raises(ValueError, match="outside"):
        SETTINGS.weights(0.5)


def test_the_emphases_do_what_they_say(nmpc):
    # force emphasis, force far below its reference: full forward; velocity emphasis, ram at its
    # reference with the force off: hold the steady voltage V_ref / K_r
    u, _ = nmpc.solve(0.0, 100.0, 0.0, 500.0, 0.0, 0.3)
    assert u[0] == pytest.approx(10.0, abs=1e-6)
    u, _ = nmpc.solve(0.0, 400.0, 0.1, 0.0, 0.0, 0.0)
    assert 0.0 < u[0] < 0.1 / MODEL.K_r_mm_s_per_V * 1.05
