"""Paper II's pieces off line: the force model (eq. 18-20), the force aggregation (eq. 21-24) and
its gain table, the milling controller's refusals."""
import json
from dataclasses import replace
import math

import numpy as np
import pytest

from controllers.base import ControllerError, parse_settings
from controllers.errorspace import AxisModel, Weights, bottom_level, contour_row, exact_gain
from controllers.forcemodel import ForceModelError, fit, model_path
from controllers.gains import CONTOUR, Aggregation, GainTable, _key, accuracy
from controllers.milling import DecentralizedMilling, HierarchicalMilling, MillingSettings, build_command, table_inputs
from experiments.paper2.forces import per_rev_max, rev_samples
from virtual_hw.milling import MillingParams, MillingProcess

X, Y = AxisModel(9.94e-3, 1.88), AxisModel(1.04e-2, 1.76)


def _virtual_points(spindles=(6000, 7000, 8000), depths=(0.4, 0.5, 0.6), fts=(0.002, 0.004, 0.006, 0.008)):
    pts = []
    for N in spindles:
        for d in depths:
            p = MillingProcess(MillingParams(enabled=True, spindle_rpm=N, depth_of_cut_mm=d))
            for ft in fts:
                v = ft * N * 4 / 60
                pts.append((v * 60, N, d, p.max_normal_force_per_rev(v, samples=240)))
    return np.array(pts)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    a = _virtual_points()
    m = fit(a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    m.save(model_path("unit-milling"))
    return m


def test_eq18_fits_the_virtual_process(model):
    """Fitted to the virtual process's own F_n^max (no gateway): Paper II reports 0.26 % RMS."""
    assert model.rms_pct < 0.26
    assert model.spindle_rpm == (6000.0, 8000.0) and model.depth_mm == (0.4, 0.6)
    # the chip load is dominated by the cutting force: F ~ V^(alpha_C + 1)
    assert 1.8 < model.b1 < 2.1


def test_reference_feed_inverts_the_model(model):
    V = model.feed_for(30.0, 7000.0, 0.5)                       # mm/min
    assert float(model.force_N(V, 7000.0, 0.5)) == pytest.approx(30.0, rel=1e-9)
    p = MillingProcess(MillingParams(enabled=True))
    assert p.max_normal_force_per_rev(V / 60.0) == pytest.approx(30.0, rel=0.01)   # the process agrees
    with pytest.raises(ForceModelError, match="spindle speed 12000 rpm is outside"):
        model.feed_for(30.0, 12000.0, 0.5)
    with pytest.raises(ForceModelError, match="depth of cut 0.1 mm is outside"):
        model.feed_for(30.0, 7000.0, 0.1)


def test_aggregation_is_the_force_linearisation(model):
    """c (eq. 24) is dF/dV_x in N per mm of axis error change over one sample (60/T mm/min per mm)."""
    T, N, d = 1e-3, 7000.0, 0.5
    vx, vy = 150.0, 60.0                                          # mm/min
    V = math.hypot(vx, vy)
    c = model.c_at(V, N, d, T)
    h = 1e-4
    dF = (model.force_N(math.hypot(vx + h, vy), N, d) - model.force_N(math.hypot(vx - h, vy), N, d)) / (2 * h)
    assert c * vx / V == pytest.approx(60.0 / T * float(dF), rel=1e-5)


def test_force_row_and_gain():
    assert contour_row(2.0, 3.0, "force").tolist() == [[0, -2.0, 2.0, 0, -3.0, 3.0]]
    with pytest.raises(ValueError, match="aggregation form"):
        contour_row(1.0, 1.0, "torque")
    A, B = bottom_level(X, Y)
    K0 = exact_gain(A, B, Weights(0.0, 1.0, 1e3), 0.0, 0.0, "force")
    Kf = exact_gain(A, B, Weights(1e-3, 1.0, 1e3), 2e4, 5e3, "force")
    assert not np.allclose(K0, Kf)
    # the q c^2 ~ 1e7 against q_b = 1e-3 nodes that defeat the balanced solver still solve
    Kh = exact_gain(A, B, Weights(1e-3, 1e-3, 1e3), -1289.0, -94615.0, "force")
    assert np.all(np.isfinite(Kh))


def test_weights_stated_for_axis_errors_in_um_are_the_same_minimiser_scaled(model):
    """weights_unit = "um": x_um' Q_b x_um = 1e6 x_mm' Q_b x_mm, and the force (N) and input (V)
    terms do not change, so the gain is the one of q 1e-6, q_b, r_b 1e-6 in mm, and it is
    another gain (and another table) than the mm reading's."""
    from controllers.milling import weights
    um = MillingSettings(q=1e-3, q_b=5.0, weights_unit="um", model="unit-milling")
    w = weights(um)
    assert (w.q, w.q_b, w.r_b) == pytest.approx((1e-9, 5.0, 1e-3))
    A, B = bottom_level(X, Y)
    c = (2e4, 5e3)
    K_um = exact_gain(A, B, w, *c, "force")
    # the same cost with Q_b scaled up by 1e6 instead (q_b = 5e6 in mm: past the setting's range)
    K_big = exact_gain(A, B, Weights(1e-3, 5e6, 1e3), *c, "force")
    assert np.allclose(K_um, K_big, rtol=1e-6, atol=1e-9)
    assert not np.allclose(K_um, exact_gain(A, B, weights(replace(um, weights_unit="mm")), *c, "force"))
    x, y, w2, n, agg = table_inputs(um, model)
    assert w2 == w and "weights_unit='um'" in build_command(um)
    with pytest.raises(ControllerError, match="allowed: mm, um"):
        parse_settings(MillingSettings, ['weights_unit="cm"'])


def test_force_table_accuracy_and_keys(model):
    s = MillingSettings(q=1e-3, q_b=1e-3, model="unit-milling")
    x, y, w, n, agg = table_inputs(s, model)
    assert agg.form == "force" and agg.c_max > 1e4 and agg.c_scale > 0
    t = GainTable.cached(x, y, w, 41, agg=agg)
    acc = accuracy(t, x, y, w, samples=60)
    assert acc["max_rel_err"] < 3e-3, acc
    # Paper I's keys did not move (its cached tables stay valid); another form is another key
    assert _key(x, y, w, 61) == _key(x, y, w, 61, CONTOUR)
    assert _key(x, y, w, 61, agg) != _key(x, y, w, 61)
    with pytest.raises(ValueError, match="aggregation form"):
        Aggregation("torque")


def test_controller_refuses_missing_model_and_table(model, tmp_path):
    with pytest.raises(ControllerError, match="hil identify milling --rig nowhere"):
        HierarchicalMilling(MillingSettings(model="nowhere"))
    with pytest.raises(ControllerError, match="hil build gains --controller milling"):
        HierarchicalMilling(MillingSettings(model="unit-milling", q=3e-3, q_b=0.7))
    with pytest.raises(ControllerError, match="spindle speed 9000 rpm is outside"):
        DecentralizedMilling(MillingSettings(model="unit-milling", spindle_rpm=9000.0))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"version": 99}))
    with pytest.raises(ControllerError, match="version"):
        DecentralizedMilling(MillingSettings(model=str(bad)))
    # q = 0 needs no table; the feed comes from the model
    c = DecentralizedMilling(MillingSettings(model="unit-milling"))
    assert c.settings.speed_mm_s == pytest.approx(model.feed_for(30.0, 7000.0, 0.5) / 60.0)


def test_per_revolution_maximum():
    assert rev_samples(7000.0, 1e-3) == 9 and rev_samples(6000.0, 1e-3) == 10
    f = np.array([0.0, 5.0, 1.0, 0.0, 0.0, 0.0, 2.0])
    assert per_rev_max(f, 3).tolist() == [0.0, 5.0, 5.0, 5.0, 1.0, 0.0, 2.0]


def test_the_milling_controller_commands_the_spindle_and_z_of_its_program(model, tmp_path):
    """On a rig with u_spindle and u_z (their scales in RigInfo.parameters) the controller sends the
    program's S and Z as volts in the rig's output order; a scale missing, a program beyond an
    output's range, and a program cutting at two depths are refused; the contour controllers refuse
    a rig with outputs they do not command."""
    from controllers.contour import HierarchicalContour
    from hillink.protocol import OutputInfo, RigInfo, Sample, SignalInfo
    prog = tmp_path / "p.nc"
    prog.write_text("G21 G90\nS6500 M3\nG0 Z2\nG1 Z-0.5 F60\nG1 X1 F120\nG0 Z2\nM5\nM30\n")
    sigs = (SignalInfo("x_mm", "mm"), SignalInfo("y_mm", "mm"))
    outs = (OutputInfo("u_x", "V", -10, 10, 0), OutputInfo("u_y", "V", -10, 10, 0),
            OutputInfo("u_z", "V", -10, 10, 6.1043), OutputInfo("u_spindle", "V", 0, 10, 0))
    scales = {"u_spindle": {"per_V": 1023.0, "unit": "rpm"}, "u_z": {"per_V": 0.8191, "unit": "mm"}}
    rig = RigInfo("r", "cnc", 1e-3, "lockstep", sigs, outs, {"output_scales": scales})
    c = DecentralizedMilling(MillingSettings(model="unit-milling", contour=str(prog), spindle_rpm=6500.0))
    c.reset(rig)
    index = {"x_mm": 0, "y_mm": 1}
    u = c.step(Sample(0, 0.0, [0.0, 0.0], index))
    assert len(u) == 4 and u[2] == pytest.approx(2.0 / 0.8191) and u[3] == pytest.approx(6500.0 / 1023.0)  # Z2, S6500
    i = int(np.argmin(c.z_ref_mm))
    assert c.step(Sample(i, i * 1e-3, [0.0, 0.0], index))[2] == pytest.approx(-0.5 / 0.8191)    # in the cut
    n = len(c.ref) - 1
    assert c.step(Sample(n, n * 1e-3, [1.0, 0.0], index))[2:] == [pytest.approx(2.0 / 0.8191), 0.0]   # lifted, M5
    with pytest.raises(ControllerError, match="has no scale in mm per V"):
        c.reset(RigInfo("r", "cnc", 1e-3, "lockstep", sigs, outs, {"output_scales": {"u_spindle": scales["u_spindle"]}}))
    fast = tmp_path / "fast.nc"
    fast.write_text(prog.read_text().replace("S6500", "S12000"))
    hi = DecentralizedMilling.__new__(DecentralizedMilling)
    with pytest.raises(ControllerError, match="spindle speed 12000 rpm is outside"):   # the force model's range first
        hi.__init__(MillingSettings(model="unit-milling", contour=str(fast), spindle_rpm=12000.0))
    two = tmp_path / "two.nc"
    two.write_text("G21 G90\nS7000 M3\nG0 Z2\nG1 Z-0.5 F60\nG1 X1 F120\nG1 Z-0.3\nG1 X2\nM30\n")
    with pytest.raises(ControllerError, match=r"cuts at 0.3 mm \(line 7\), 0.5 mm \(line 5\) deep"):
        DecentralizedMilling(MillingSettings(model="unit-milling", contour=str(two)))
    with pytest.raises(ControllerError, match="does not command.*milling controllers"):
        HierarchicalContour(__import__("controllers.contour", fromlist=["ContourSettings"]).ContourSettings(q=0.0)).reset(rig)


def test_corner_phase_sizes_move_the_right_corner_over_one_tooth_period(model):
    """``hil report milling --corner-phases N``: N diamonds whose right corner (two edges, size /
    cos 20 deg of path, at the model's feed) comes j/N of a tooth period later; the interpolator
    turns it at that instant."""
    from controllers.trajectories import diamond, interpolate
    from experiments.paper2.run import MillingSpec, corner_phase_sizes, reference_feed_of
    spec = MillingSpec(controller="decentralized", q_b=10.0, model="unit-milling")
    feed = reference_feed_of(spec)
    assert feed == pytest.approx(model.feed_for(30.0, 7000.0, 0.5) / 60.0)
    sizes, span = corner_phase_sizes(spec, 8)
    assert span == pytest.approx(60.0 / (7000.0 * 4))                    # the virtual cut's 4 flutes
    t = [s / math.cos(math.radians(20.0)) / feed for s in sizes]
    assert sizes[0] == 4.0 and np.allclose(np.diff(t), span / 8, rtol=1e-9, atol=0.0)
    ks = [interpolate(diamond(s, feed)).corner_k["right"] for s in sizes]
    assert ks[-1] - ks[0] in (1, 2) and ks == sorted(ks)                 # 1.9 ms of corner: one or two samples later
    assert corner_phase_sizes(spec, 1)[0] == [4.0]
    with pytest.raises(ValueError, match="at least 1"):
        corner_phase_sizes(spec, 0)
    no_cut = MillingSpec(controller="decentralized", model="unit-milling", overrides=("devices.milling.enabled=false",))
    assert corner_phase_sizes(no_cut, 4)[1] == pytest.approx(60.0 / 28000.0)   # the rig still states its 4 flutes


def test_report_milling_refuses_a_bad_rig_setting_and_phase_count_before_running(tmp_path, capsys):
    from experiments.__main__ import main
    out = tmp_path / "rep"
    assert main(["report", "milling", "--corner-phases", "0", "--out", str(out)]) == 2
    assert "allowed 1-64" in capsys.readouterr().err and not out.exists()
    assert main(["report", "milling", "--set", "drivers.x.resolutio=1", "--out", str(out)]) != 0
    assert "drivers.x.resolutio: unknown key" in capsys.readouterr().err and not out.exists()


def test_the_force_cap_bounds_the_next_samples_feed(model):
    """``force_cap_N``: each axis's command is bounded so the axis model's speed at the next sample
    (v' = p v + K (1 - p) u) keeps the vector feed within the model's feed for the cap; the bounded
    voltage goes into the law's history; a command within the bound is left alone."""
    from hillink.protocol import OutputInfo, RigInfo, SignalInfo
    c = DecentralizedMilling(MillingSettings(model="unit-milling", force_cap_N=70.0))
    c.reset(RigInfo("r", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"), SignalInfo("y_mm", "mm")),
                    (OutputInfo("u_x", "V", -10, 10, 0), OutputInfo("u_y", "V", -10, 10, 0)), {}))
    v_cap = model.feed_for(70.0, 7000.0, 0.5) / 60.0
    assert c._v_cap == pytest.approx(v_cap) and 4.0 < v_cap < 6.0          # ~1.5x the 30 N feed (F ~ V^1.96)
    (px, gx), (py, gy) = c._drive
    for vx, vy in ((-4.5, -1.0), (3.0, 1.0), (0.0, 5.9), (-6.5, 0.5)):
        c.feed = (vx * 60.0, vy * 60.0)                                     # mm/min, as the aggregation leaves it
        u = [-10.0, 10.0]
        c.ux[0] = c.uy[0] = 99.0
        c._cap(u)
        nx, ny = px * vx + gx * u[0], py * vy + gy * u[1]
        assert abs(nx) <= math.sqrt(max(v_cap**2 - vy**2, 0.0)) + 1e-9
        assert abs(ny) <= math.sqrt(max(v_cap**2 - vx**2, 0.0)) + 1e-9
        for hist, w, asked in ((c.ux, u[0], -10.0), (c.uy, u[1], 10.0)):    # a bounded command: the history holds it
            assert hist[0] == (w if w != asked else 99.0)
    n = c.capped
    assert n >= 4                                                           # every case above overspeeds an axis
    c.feed = (3.0 * 60.0, 1.0 * 60.0)
    u = [0.5, 0.2]
    c._cap(u)
    assert u == [0.5, 0.2] and c.capped == n
    with pytest.raises(ControllerError, match="must be above force_ref_N = 30 N"):
        DecentralizedMilling(MillingSettings(model="unit-milling", force_cap_N=30.0))
    assert DecentralizedMilling(MillingSettings(model="unit-milling"))._v_cap == 0.0    # off by default (Paper II)
