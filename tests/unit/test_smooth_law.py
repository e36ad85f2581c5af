"""The smooth voltage law (controllers.errorspace.SmoothLaw) and the smoothness figures (experiments.smoothness)."""
from __future__ import annotations

import numpy as np
import pytest

from controllers.contour import ContourSettings, HierarchicalContour
from controllers.errorspace import (AxisModel, SmoothLaw, Weights, bottom_level, coulomb_steps, exact_gain, observer_gain,
                                    smooth_axis, smooth_gain, zpetc_steps)
from controllers.gains import GainTable
from experiments import smoothness
from hillink.protocol import Sample
from tests.unit.inprocess import INDEX, RIG, paper1_axes

MX = AxisModel(9.943e-3, 1.882)
MY = AxisModel(1.044e-2, 1.764)
T = 1e-3
RES = 1.075e-4          # mm per count


def test_an_alternating_command_is_all_reversals_and_high_frequency():
    k = np.arange(1000)
    u = 4.0 + 0.5 * (-1.0) ** k
    f = smoothness.one(u, np.ones(len(u), bool), T)
    assert f["step_rms_V"] == pytest.approx(1.0, rel=1e-6)
    assert f["reversing_steps"] == 1.0
    assert f["power_above_quarter_fs"] > 0.99


def test_a_smooth_command_has_no_reversals_and_no_high_frequency():
    t = np.arange(1000) * T
    u = 2.0 + 1.0 * t + 0.5 * np.sin(2 * np.pi * 5 * t)
    f = smoothness.one(u, np.ones(len(u), bool), T)
    assert f["reversing_steps"] == 0.0
    assert f["power_above_quarter_fs"] < 1e-3
    assert f["step_rms_V"] < 0.02


def test_steps_of_a_few_dac_codes_are_not_reversals_and_masks_split_stretches():
    u = 3.0 + smoothness.DAC_CODE_V * (-1.0) ** np.arange(500)     # one code back and forth
    assert smoothness.one(u, np.ones(500, bool), T)["reversing_steps"] == 0.0
    mask = np.ones(500, bool)
    mask[200:210] = False
    assert smoothness.stretches(mask) == [(0, 200), (210, 500)]
    assert smoothness.one(np.arange(500.0), mask, T)["step_rms_V"] == pytest.approx(1.0)    # no step across the gap


def test_the_papers_law_has_an_alternating_mode_the_smooth_law_does_not():
    """Eq. (25) divides by b1 + b2 z^-1 + b3 z^-2 = (1 - z^-1)(b1' + b2' z^-1): its volts carry the
    pole -b2'/b1' near -1. The smooth law's closed loop has no eigenvalue on the negative real axis
    anywhere near -1 (checked on the aggregation of a diamond edge and with q = 0)."""
    b1p, b2p = MX.zoh
    assert -b2p / b1p < -0.95
    roots = np.roots(MX.b)
    assert min(roots.real) < -0.95
    law = SmoothLaw()
    A = np.zeros((8, 8))
    B = np.zeros((8, 2))
    for i, m in enumerate((MX, MY)):
        Ai, Bi = smooth_axis(m)
        A[4 * i:4 * i + 4, 4 * i:4 * i + 4], B[4 * i:4 * i + 4, i] = Ai, Bi[:, 0]
    for w, c in ((Weights(1e-3, 0.1), (0.34, -0.94)), (Weights(0.1, 1e-3), (0.34, -0.94)), (Weights(0.0, 0.1), (0, 0))):
        K = smooth_gain(MX, MY, w, law, *c)
        ev = np.linalg.eigvals(A - B @ K)
        assert max(abs(ev)) < 1.0
        assert min(ev.real) > -0.5, ev


def test_zpetc_steps_bring_the_feed_and_take_it_away_and_leave_nothing_on_a_line():
    v = 8.0                                                    # mm/s
    r = np.r_[np.zeros(5), np.arange(1, 300) * v * T, np.full(50, 299 * v * T)]
    du, left = zpetc_steps(r, MX)
    assert len(du) == len(r) == len(left)
    assert du[:200].sum() == pytest.approx(v / MX.K, rel=1e-9)     # the volts the feed needs
    assert du.sum() == pytest.approx(0.0, abs=1e-9)                # and back to rest
    assert np.abs(left[20:290]).max() < 1e-12                      # exact on a constant feed


def test_the_observer_estimates_below_a_count_and_the_table_holds_the_smooth_gain(tmp_path, monkeypatch):
    L = observer_gain(MX, SmoothLaw(), 1.075e-4)
    assert L.shape == (4,) and 0 < L[2] < 0.5 and L[3] == pytest.approx(0.0, abs=1e-9)
    monkeypatch.setenv("HIL_CACHE", str(tmp_path))
    w, law = Weights(0.1, 1e-3), SmoothLaw()
    t = GainTable.cached(MX, MY, w, 9, law=law)
    assert t.table.shape == (11, 11, 16)
    assert GainTable.path_for(MX, MY, w, 9, law=law) != GainTable.path_for(MX, MY, w, 9)
    assert GainTable.load(MX, MY, w, 9) is None                    # the paper's law's table is another artifact
    K = smooth_gain(MX, MY, w, law, 0.75, -0.75)                   # a node of the 9-node grid
    assert np.allclose(t.lookup(0.75, -0.75), K, rtol=1e-9, atol=1e-9 * np.abs(K).max())
    A, B = bottom_level(MX, MY)
    assert exact_gain(A, B, w, 0.75, -0.75).shape == (2, 6)
    with pytest.raises(ValueError, match="smoothing"):
        SmoothLaw(smoothing=0.0)


def held_run(hold: int, at: int = 400) -> np.ndarray:
    """Case I on the diamond in process with the smooth law and counts of 0.1075 um; the DAC holds
    its previous volts for ``hold`` samples from sample ``at`` (a late command, a slewing release),
    told to the controller through ``applied``. Returns the axes' positions (mm) per sample."""
    c = HierarchicalContour(ContourSettings(q=1e-3, q_b=0.1, voltage_law="smooth"))
    c.reset(RIG)
    ax, ay = paper1_axes(friction=False)
    applied, X = None, []
    for k in range(at + 250):
        u = c.step(Sample(k, k * 1e-3, [round(ax.x_mm / RES) * RES, round(ay.x_mm / RES) * RES], INDEX, applied=applied))
        if at <= k < at + hold:
            u = list(applied)
        applied = list(u)
        ax.step(u[0])
        ay.step(u[1])
        X.append((ax.x_mm, ay.x_mm))
    return np.array(X)


def test_volts_the_dac_held_instead_are_taken_into_the_observer():
    """A command held for ten samples at the diamond's right corner (the volts reversing) moves the
    axes ~45 um off the undisturbed run; the observer takes the held volts in (``_smooth_step``'s
    ``held``), so they are back within 0.05 um 50 samples after the hold. With the correction's
    sign reversed they overshoot by ~67 um and are still 8 um off there."""
    at = 662
    free, held = held_run(0, at), held_run(10, at)
    dev = np.abs(held - free).max(axis=1) * 1e3                   # um
    assert dev[at:at + 10].max() > 20.0                            # the hold did disturb the axes
    assert dev[at + 60:].max() < 0.05, dev[at + 10:].max()


def test_the_friction_feed_forward_steps_where_the_reference_reverses_and_rests():
    """``level * sign(v)`` held per sample: one step of +level at the start, 2 x level at a
    reversal, -level where the reference comes to rest, nothing else."""
    r = np.r_[np.zeros(3), np.arange(1, 11) * 0.008, 0.08 - np.arange(1, 11) * 0.008, np.zeros(5)]
    du = coulomb_steps(r, 0.05, T)
    nz = {int(i): round(float(du[i]), 6) for i in np.nonzero(np.abs(du) > 1e-12)[0]}
    assert nz == {2: 0.05, 12: -0.1, 22: 0.05}, nz
    assert du.sum() == pytest.approx(0.0, abs=1e-12)
