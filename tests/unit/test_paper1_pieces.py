"""Paper I's pieces off line: the error-space model, the gains, the paths, the G-code reader."""
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import cont2discrete

from controllers.errorspace import AxisModel, Weights, bottom_level, exact_gain
from controllers.gains import GainTable, accuracy
from controllers.gcode import gcode
from controllers.trajectories import PathError, diamond, freeform, interpolate

X = AxisModel(9.943e-3, 1.882)
Y = AxisModel(1.044e-2, 1.764)


def test_zoh_coefficients_match_an_independent_discretisation():
    """(b1' z + b2') / ((z - 1)(z - p)) is the ZOH of K / (tau s^2 + s): compare with scipy."""
    for m in (X, Y):
        num, den, _ = cont2discrete(([m.K], [m.tau_s, 1.0, 0.0]), m.T, method="zoh")
        num = np.trim_zeros(np.ravel(num), "f")
        b1p, b2p = m.zoh
        assert np.allclose(num, [b1p, b2p], rtol=1e-9)
        assert np.allclose(den, [1.0, -(1 + m.p), m.p], rtol=1e-12)
        # and the IMP form is that times (z - 1)/(z - 1)
        a1, a2, a3 = m.a
        b1, b2, b3 = m.b
        assert np.allclose(np.polymul([1.0, -1.0], den), [1.0, a1, a2, a3])
        assert np.allclose(np.polymul([1.0, -1.0], [b1p, b2p]), [b1, b2, b3])


def test_error_space_model_predicts_the_plant():
    """Drive the exact plant; the difference equation of eq. (6) reproduces its positions."""
    from virtual_hw.axis import FeedDriveAxis   # the test may look at both sides
    ax = FeedDriveAxis(X.tau_s, X.K, X.T)
    rng = np.random.default_rng(3)
    u = rng.uniform(-5, 5, 300)
    xs = [0.0]
    for v in u:
        ax.step(v)
        xs.append(ax.x_mm)
    a1, a2, a3 = X.a
    b1, b2, b3 = X.b
    for k in range(4, 300):
        pred = -a1 * xs[k - 1] - a2 * xs[k - 2] - a3 * xs[k - 3] + b1 * u[k - 1] + b2 * u[k - 2] + b3 * u[k - 3]
        assert pred == pytest.approx(xs[k], abs=1e-12)


def test_gain_is_stabilising_and_q_zero_decouples():
    A, B = bottom_level(X, Y)
    for w in (Weights(1e-3, 0.1), Weights(0.1, 1e-3), Weights(0.0, 0.1)):
        K = exact_gain(A, B, w, 0.34, -0.94)
        assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0
    K0 = exact_gain(A, B, Weights(0.0, 0.1), 0.34, -0.94)
    assert np.allclose(K0[0, 3:], 0) and np.allclose(K0[1, :3], 0)           # no coupling at q = 0
    Kq = exact_gain(A, B, Weights(0.1, 1e-3), 0.34, -0.94)
    assert np.max(np.abs(Kq[0, 3:])) > 1e-3                                     # coupling at q > 0


def test_gain_table_accuracy_within_1e3():
    """The most contour-weighted case's table (Paper I case V's, the hardest), from the suite's
    shared cache: the HIL runs of case V build the same artifact (the same key), so it is built
    once per test session (~70 s), not once more here."""
    w = Weights(0.1, 1e-3)
    t = GainTable.cached(X, Y, w, n=61)
    assert accuracy(t, X, Y, w, 150)["max_rel_err"] < 1e-3


def test_a_gain_table_is_cached_by_its_inputs(tmp_path, monkeypatch):
    monkeypatch.setenv("HIL_CACHE", str(tmp_path))
    w = Weights(0.1, 1e-3)
    t = GainTable.cached(X, Y, w, n=11)
    assert t.meta["cached"] is False
    again = GainTable.cached(X, Y, w, n=11)     # from the artifact
    assert again.meta["cached"] is True and np.array_equal(again.table, t.table)
    assert len(list((tmp_path / "gains").glob("gains-*.npz"))) == 1
    other = GainTable.cached(X, Y, Weights(0.1, 1e-2), n=11)
    assert len(list((tmp_path / "gains").glob("gains-*.npz"))) == 2 and other.n == 11


def test_diamond_geometry_and_speeds():
    d = diamond(10.0, 8.0)
    r = interpolate(d)
    v = np.hypot(np.diff(r.x[:r.moving_samples]), np.diff(r.y[:r.moving_samples])) / 1e-3
    assert np.percentile(v, 5) == pytest.approx(8.0, abs=1e-6)
    vx0, vy0 = (r.x[11] - r.x[10]) / 1e-3, (r.y[11] - r.y[10]) / 1e-3
    assert (vx0, vy0) == pytest.approx((7.5175, 2.7362), abs=1e-3)           # 7.51 / 2.73 mm/s (REFERENCE)
    assert (r.x[0], r.y[0]) == (0.0, 0.0)
    assert set(r.corner_k) == {"top", "right", "bottom", "left"}
    assert d.distance(np.array([[10.0, 0.0], [10.01, 0.0], [5.0, 0.0]])) == pytest.approx([0.0, 0.01, 5 * math.sin(math.radians(20))])


def test_freeform_curvature_varies_continuously():
    f = freeform(10.0, 8.0)
    r = interpolate(f)
    rho = r.rho[:r.moving_samples]
    assert rho.min() == pytest.approx(0.375 * 5.0, rel=1e-3)
    assert np.any(rho > 100.0)                                                  # inflections
    th = np.unwrap(r.theta[:r.moving_samples])
    assert np.max(np.abs(np.diff(th))) < 8.0 * 1e-3 / rho.min() * 1.01          # no kinks
    assert f.distance(np.c_[r.x[::97], r.y[::97]]).max() < 1e-6                  # 1 nm: far below 0.1 um


def test_gcode_lines_and_arcs():
    p = gcode("G21 G90 (mm, absolute)\nN10 G01 X5 Y0 F480\nG03 X5 Y4 I0 J2 ; half circle\nG02 X1 Y4 R2\nG91 G01 X-1 Y-4\n")
    kinds = [type(q).__name__ for q in p.parts]
    assert kinds == ["Line", "Arc", "Arc", "Line"]
    assert p.parts[1].length == pytest.approx(math.pi * 2)
    assert p.parts[3].p1 == pytest.approx((0.0, 0.0))
    assert p.parts[0].feed == pytest.approx(8.0)
    inch = gcode("G20 G01 X1 F10")
    assert inch.parts[0].p1 == pytest.approx((25.4, 0.0)) and inch.parts[0].feed == pytest.approx(25.4 * 10 / 60)


@pytest.mark.parametrize("text,line,words", [
    ("G01 X1\nG05 X2\n", 2, "G5 is not supported"),
    ("G01 X1 F480\nG01 X2 Y1 A3\n", 2, "A3 is not supported"),
    ("G01 X1\nM03\n", 2, "M3"),
    ("G00 X0 Y0\nG01 X1\nG02 X5 Y0\n", 3, "needs I/J"),
    ("G01 X1 F9000\n", 1, "mm/s"),
    ("X1 Y1\n", 1, "before any G00"),
    ("G01 X1 &\n", 1, "cannot read"),
    ("G02 X10 Y0 R2\n", 1, "cannot join"),
])
def test_malformed_gcode_is_refused_with_its_line_number(text, line, words):
    with pytest.raises(PathError) as e:
        gcode(text)
    assert str(e.value).startswith(f"line {line}:") and words in str(e.value)


def test_the_controller_loads_the_artifact_and_never_builds_it(tmp_path, monkeypatch):
    """A curved path needs the gain table: missing, the controller refuses with the command that
    builds it; ``hil build gains`` builds it once (keyed by its inputs); then the controller loads it."""
    import json
    import subprocess
    import sys

    from controllers.base import ControllerError, parse_settings
    from controllers.contour import ContourSettings, HierarchicalContour

    monkeypatch.setenv("HIL_CACHE", str(tmp_path))
    sets = ["contour=\"freeform\"", "q=0.1", "q_b=0.001", "grid=21"]
    s = parse_settings(ContourSettings, sets)
    with pytest.raises(ControllerError, match=r"build it first: hil build gains --set q=0.1 --set q_b=0.001 --set grid=21"):
        HierarchicalContour(s)
    assert not (tmp_path / "gains").exists()          # the constructor built nothing
    cmd = [sys.executable, "-m", "experiments", "build", "gains", "--set", "q=0.1", "--set", "q_b=0.001",
           "--set", "grid=21", "--json"]
    first = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    again = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)
    assert (first["cached"], again["cached"]) == (False, True) and first["path"] == again["path"]
    assert first["version"] == 1 and first["grid"] == 21
    c = HierarchicalContour(s)
    assert c.table is not None and c.table.meta["path"] == first["path"]
    # another weight is another artifact; a damaged one is not trusted
    with pytest.raises(ControllerError, match="no gain table"):
        HierarchicalContour(parse_settings(ContourSettings, [*sets[:2], "q_b=0.01", "grid=21"]))
    Path(first["path"]).write_bytes(b"not a table")
    with pytest.raises(ControllerError, match="no gain table"):
        HierarchicalContour(s)
    bad = subprocess.run([sys.executable, "-m", "experiments", "build", "gains", "--set", "contour=x"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "depends only on q, q_b" in bad.stderr
