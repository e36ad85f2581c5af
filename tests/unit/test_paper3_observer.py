"""Paper III's adaptive disturbance observer, eq. (8)-(10), against the virtual extruder whose paste
is 30 % off the controller's nominal model (the controller's own model, ``controllers.extrusion``)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.extrusion import D_HAT_DOMAIN_N_S, DisturbanceObserver, ExtrusionModel, basis
from virtual_hw.extruder import PASTES, Extruder, ExtruderParams

T = 1e-3
RESOLUTION_N = 7.0


def run(paste: str, factor: float, seconds: float = 1.0):
    """Force-controlled start-up to 400 N with the extrusion-speed feedforward, the load cell's
    noise and 7 N quantisation on: (true force, observer estimate, open-loop model, d_hat) per sample."""
    pp = PASTES[paste]
    plant = Extruder(ExtruderParams(paste=paste), T)
    model = ExtrusionModel(slope_um_s_per_N=pp.slope_um_s_per_N * factor, offset_um_s=pp.offset_um_s * factor,
                           l0_mm=pp.l0_mm)
    obs = DisturbanceObserver(model, T)
    F_open = None
    rows = []
    for k in range(int(seconds / T)):
        F_meas = round(plant.load_cell_reading_N() / RESOLUTION_N) * RESOLUTION_N
        V = plant.ram.v_mm_s
        if F_open is None:
            F_open = F_meas
        F_hat = obs.F_hat_N if obs.F_hat_N == obs.F_hat_N else F_meas
        rows.append((plant.force_N, F_hat, F_open, obs.d_hat_N_s))
        obs.update(F_meas, V)
        F_open += T * model.force_rate_N_s(F_open, V)         # the nominal model, uncorrected
        u = 0.05 * (400.0 - F_meas) + (0.03 / 0.333 if k * T > 0.3 else 0.0)
        plant.step(max(-10.0, min(10.0, u)))
    return np.array(rows)


@pytest.mark.parametrize("paste, factor", [("gypsum-run", 0.7), ("gypsum-run", 1.3),
                                           ("alumina60-run", 0.7), ("alumina60-run", 1.3)])
def test_the_observer_predicts_the_force_tenfold_better_than_the_open_loop_model(paste, factor):
    r = run(paste, factor)
    F, F_hat, F_open, d_hat = r.T
    w = slice(int(0.4 / T), int(0.5 / T))                      # 0.4-0.5 s after the start
    err_obs = math.sqrt(np.mean((F_hat[w] - F[w]) ** 2))
    err_open = math.sqrt(np.mean((F_open[w] - F[w]) ** 2))
    assert err_open >= 10.0 * err_obs, (err_open, err_obs)
    assert err_obs < RESOLUTION_N / 3                           # below the load cell's resolution
    lo, hi = D_HAT_DOMAIN_N_S
    assert lo <= d_hat.min() and d_hat.max() <= hi


def test_an_exact_model_leaves_nothing_to_estimate():
    pp = PASTES["gypsum-run"]
    plant = Extruder(ExtruderParams(paste="gypsum-run", load_cell_noise_N=0.0), T)
    model = ExtrusionModel(slope_um_s_per_N=pp.slope_um_s_per_N, offset_um_s=pp.offset_um_s, l0_mm=pp.l0_mm,
                           F_fp_N=plant.p.F_fp_N, plunger_diameter_mm=plant.p.plunger_diameter_mm)
    obs = DisturbanceObserver(model, T)
    for k in range(500):
        obs.update(plant.force_N, plant.ram.v_mm_s)           # the true force: no quantisation
        plant.step(2.0)
    assert abs(obs.F_hat_N - plant.force_N) < 1.0
    assert abs(obs.d_hat_N_s) < 0.05 * abs(model.force_rate_N_s(plant.force_N, plant.ram.v_mm_s))


def test_model_and_basis():
    m = ExtrusionModel()
    A = math.pi * 29.5 ** 2 / 4
    assert m.G_N_per_mm(200.0) == pytest.approx((200 - 20 + A * 0.101325) ** 2 / (A * 0.101325 * 1.0))
    assert m.V_a_mm_s(0.0) == 0.0                              # below the line's zero the paste does not flow
    assert m.force_rate_N_s(m.steady_force_N(0.01), 0.01) == pytest.approx(0.0, abs=1e-9)
    phi = basis(400.0, 1.665, np.zeros(7))
    assert phi.tolist() == pytest.approx([0.125, 0.25, 0.5, 0.125, 0.25, 0.5, 1.0])


def test_the_ram_velocity_and_the_observer_use_the_samples_time():
    """A skipped slot is a longer step, not a faster ram: the window velocity divides by the
    samples its positions were measured at (a repeated position adds nothing), and an observer
    update over n periods moves its estimate as n updates of one period would, to first order."""
    from controllers.extrusion import WindowVelocity
    T = 1e-3
    v = WindowVelocity(10, T)
    for k in range(10):
        v.update(0.01 * k, k)                                   # 10 mm/s
    assert v.update(0.01 * 14, 14) == pytest.approx(10.0)        # 4 slots skipped: still 10 mm/s
    assert v.update(0.01 * 14, 14) == pytest.approx(10.0)        # the same (late) position again
    plain = WindowVelocity(10, T)
    assert [plain.update(0.01 * k) for k in range(3)][-1] == pytest.approx(10.0)   # no k: a period apart
    m = ExtrusionModel()
    one, three = DisturbanceObserver(m, T), DisturbanceObserver(m, T)
    for obs in (one, three):
        obs.update(300.0, 0.0)
    for _ in range(3):
        one.update(310.0, 0.01)
    three.update(310.0, 0.01, periods=3)
    assert three.F_hat_N - 300.0 == pytest.approx(one.F_hat_N - 300.0, rel=0.3)
    skipped = DisturbanceObserver(m, T)
    skipped.update(300.0, 0.0)
    skipped.update(310.0, 0.01)                                  # one period where three passed
    assert abs(skipped.F_hat_N - one.F_hat_N) > abs(three.F_hat_N - one.F_hat_N)


def test_the_ram_velocity_skips_a_position_that_never_came_and_restarts_with_the_samples():
    from controllers.extrusion import WindowVelocity
    v = WindowVelocity(10, 1e-3)
    assert v.update(math.nan, 0) == 0.0
    for k in range(1, 6):
        v.update(0.01 * k, k)
    assert v.update(math.nan, 6) == pytest.approx(10.0)           # NaN: the last velocity holds
    assert v.update(0.01 * 3, 7 - 4) == pytest.approx(10.0)       # a late answer (older): no news
    assert v.update(5.0, 10_000) == pytest.approx((5.0 - 0.01) / (9_999 * 1e-3))   # a long gap: its time
    assert v.update(1.0, 3) == 0.0 and v.update(1.001, 4) == pytest.approx(1.0)   # a new run
    m = ExtrusionModel()
    from controllers.extrusion import ObserverSettings
    stiff = DisturbanceObserver(m, 1e-3, ObserverSettings(K_obs_1_s=900.0))
    stiff.update(300.0, 0.0)
    stiff.update(400.0, 0.0, periods=5)                            # K_obs n T capped at 0.5: no overshoot
    assert 300.0 < stiff.F_hat_N < 400.0, stiff.F_hat_N
