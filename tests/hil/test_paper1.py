"""Paper I through the gateway: cases I-X (lockstep, friction on, controller in its own process).

The cases run through ``hil regress --rig cnc-virtual`` (the suite ``experiments.suites.Paper1``,
the same definition a lab reruns on its real rig): its report and JUnit file are checked here,
and its verdict is the golden-file comparison (``experiments/golden/paper1.json``), so a change
that moves a figure fails; the file is derived from measured spread by ``hil build golden``.
"""
import json
import subprocess
import sys
from xml.etree import ElementTree as ET

import pytest

from experiments.paper1.run import FREEFORM_CASES, RunSpec, run

pytestmark = pytest.mark.hil
TWO_RESOLUTIONS_UM = 0.215


@pytest.fixture(scope="module")
def regressed(tmp_path_factory):
    """``hil regress --rig cnc-virtual``: Paper I's twelve cases two at a time (each its own three
    processes and private bus; lockstep, so the figures do not depend on it); Papers II and III
    are skipped on this rig (no cut, no ram)."""
    out = tmp_path_factory.mktemp("regress")
    cmd = [sys.executable, "-m", "hiltools", "regress", "--rig", "cnc-virtual", "--out", str(out), "--no-plots", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    return r, out, json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def results(regressed):
    cases = regressed[2]["suites"]["paper1"]["cases"]
    bad = {c: v["error"] for c, v in cases.items() if v["error"]}
    assert not bad, bad
    return {c: v["metrics"] for c, v in cases.items()}


def test_steady_state_within_two_encoder_resolutions(results):
    for c, m in results.items():
        for key in ("ex", "ey", "contour"):
            assert m["steady_rms_um"][key] <= TWO_RESOLUTIONS_UM, (c, key, m["steady_rms_um"])
        assert m["steady_samples"] > 1000 and m["faults"] == [] and m["missed_commands"] == 0, c


def test_diamond_right_corner_trend(results):
    """Paper I: as q/q_b rises the right-corner contour error falls and the axial errors rise.

    It holds for the contour error as Paper I's controller defines it (eq. 26, the distance to the
    line of the edge being tracked): case V at most 0.7 x case I. The true shortest distance to
    the diamond does not fall: past the 40 deg apex it is at least the x overshoot, which grows
    with q/q_b (the controller trades x-axis error for contour error along the next edge's line).
    That finding is pinned by the golden file, not hidden.
    """
    I, V = results["I"]["corners"]["right"], results["V"]["corners"]["right"]
    assert V["contour_estimate"] <= 0.7 * I["contour_estimate"]
    assert results["IV"]["corners"]["right"]["contour_estimate"] < I["contour_estimate"]
    assert V["ex"] > I["ex"] and V["ey"] > I["ey"]
    assert V["contour"] >= I["contour"]                  # the true distance: see the docstring


def test_the_apex_law_keeps_paper1s_promise_at_the_right_corner(results):
    """Beyond the paper (issue 12): with the contour error past a sharp corner taken as the
    distance to its apex, case V's right-corner true contour error is at most 0.7 x case I's (with
    eq. 26: 1.13 x), its x overshoot is smaller than with eq. 26, and the whole diamond's largest
    true error falls from I to V. The freeform has no corner between lines: the law is eq. 26
    there, so its figures are the eq. 26 ones."""
    I, V = results["I-apex"], results["V-apex"]
    assert V["corners"]["right"]["contour"] <= 0.7 * I["corners"]["right"]["contour"]
    assert V["corners"]["right"]["ex"] < results["V"]["corners"]["right"]["ex"]
    assert V["max_transient_um"]["contour"] < I["max_transient_um"]["contour"]
    for m in (I, V):
        assert m["faults"] == [] and all(m["steady_rms_um"][k] <= TWO_RESOLUTIONS_UM for k in ("ex", "ey", "contour")), m


def test_freeform_axial_errors_rise_with_contour_emphasis(results):
    VI, X = results["VI"]["max_transient_um"], results["X"]["max_transient_um"]
    assert X["ey"] > VI["ey"]
    # the contour error stays sub-micron at every weighting (no sharp corner to overshoot)
    assert all(results[c]["max_transient_um"]["contour"] < 1.0 for c in FREEFORM_CASES)


def test_figures_match_the_golden_file(regressed):
    """hil regress's verdict: every figure of every case within its tolerance of the golden file
    (Paper I's law and the smooth law's suite)."""
    r, out, res = regressed
    failed = {(n, c): v["failed"] for n in ("paper1", "paper1-smooth") for c, v in res["suites"][n]["cases"].items()
              if not v["passed"]}
    assert r.returncode == 0 and res["passed"] and not failed, failed


#: issue 29's bounds on a steady window's command, per output
STEP_RMS_V, REVERSING, ABOVE_QUARTER_FS = 0.5, 0.20, 0.05


def test_the_smooth_law_keeps_two_encoder_resolutions_without_chatter(regressed):
    """The smooth voltage law (issue 29; suite paper1-smooth): diamond I and V, freeform X and a CAM
    program with 3 mm arcs, a dwell and Z moves, each within two encoder resolutions and the
    issue's bounds on the steady command of both axes."""
    cases = regressed[2]["suites"]["paper1-smooth"]["cases"]
    assert sorted(cases) == ["I", "V", "X", "cam"]
    for c, v in cases.items():
        m = v["metrics"]
        assert v["error"] is None and m["voltage_law"] == "smooth" and m["faults"] == [] and m["missed_commands"] == 0, c
        assert m["steady_samples"] > 1000, c
        for key in ("ex", "ey", "contour"):
            assert m["steady_rms_um"][key] <= TWO_RESOLUTIONS_UM, (c, key, m["steady_rms_um"])
        for out, f in m["smoothness"].items():
            s = f["steady"]
            assert s["step_rms_V"] <= STEP_RMS_V and s["reversing_steps"] <= REVERSING, (c, out, s)
            assert s["power_above_quarter_fs"] <= ABOVE_QUARTER_FS, (c, out, s)


def test_the_papers_law_chatters_on_the_same_rig(results):
    """The mechanism switched back: eq. (25) as printed (the reproduction's cases) steps by volts,
    reverses nearly every step and puts most of its variation above 250 Hz, in every case."""
    for c, m in results.items():
        for out, f in m["smoothness"].items():
            s = f["steady"]
            assert s["step_rms_V"] > 2.0 and s["reversing_steps"] > 0.8 and s["power_above_quarter_fs"] > 0.5, (c, out, s)


def test_hil_regress_writes_its_report_and_junit_file(regressed):
    r, out, res = regressed
    assert res["suites_skipped"] == ["paper2", "paper3"] and res["cases_run"] == 16
    assert "nothing is cut" in res["suites"]["paper2"]["skipped"] and "lacks ram" in res["suites"]["paper3"]["skipped"]
    md = (out / "report.md").read_text()
    assert "**PASSED**: 16 of 16 cases passed" in md and "| paper1 | V-apex | pass |" in md
    assert "| paper1-smooth | cam | pass |" in md
    assert "| right.contour_estimate |" in md and "software version" in md and "records/paper1_V.h5" in md
    root = ET.parse(out / "junit.xml").getroot()
    assert (root.get("tests"), root.get("failures"), root.get("skipped")) == ("18", "0", "2")
    cases = root.findall("./testsuite[@name='paper1']/testcase")
    assert [c.get("name") for c in cases] == list(res["suites"]["paper1"]["cases"])
    assert all(c.find("failure") is None and "ran on" in c.find("system-out").text for c in cases)
    assert root.find("./testsuite[@name='paper2']/testcase/skipped") is not None
    assert all((out / "records" / f"paper1_{c}.h5").is_file() for c in res["suites"]["paper1"]["cases"])


def test_a_gcode_path_with_arcs_runs(tmp_path):
    nc = tmp_path / "stadium.nc"
    nc.write_text("(a stadium: two lines, two half circles)\nG21 G90\nG01 X4 Y0 F480\nG03 X4 Y4 I0 J2\n"
                  "G01 X0 Y4\nG03 X0 Y0 I0 J-2\n")
    m = run(RunSpec(contour=str(nc), q=1e-3, q_b=0.1))
    assert m["faults"] == [] and m["missed_commands"] == 0
    assert all(v <= TWO_RESOLUTIONS_UM for v in (m["steady_rms_um"]["ex"], m["steady_rms_um"]["ey"], m["steady_rms_um"]["contour"])), m
    assert m["max_transient_um"]["contour"] < 5.0          # no sharp corner: tangent arcs


def test_malformed_gcode_is_refused_by_the_run_command(tmp_path):
    import subprocess
    import sys
    nc = tmp_path / "bad.nc"
    nc.write_text("G21\nG01 X1 Y0 F480\nG28 X2\n")
    r = subprocess.run([sys.executable, "-m", "hiltools", "run", "contour", "--contour", str(nc)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "line 3" in r.stderr and "G28" in r.stderr, r.stderr


def test_a_cam_program_with_travel_runs(tmp_path):
    """A program as CAM software posts it (header, tool change, spindle, coolant, work offset,
    plunges, a dwell, rapids at Z5, M30 and lines after it): it runs; the travel above the part is
    on the reference but left out of every figure (it passes ~1 mm from the cut contour)."""
    from pathlib import Path
    cam = Path(__file__).parent.parent / "data" / "cam_pocket.nc"
    m = run(RunSpec(contour=str(cam), q=1e-3, q_b=0.1))
    assert m["faults"] == [] and m["travel_samples"] > 500
    assert m["max_transient_um"]["contour"] < 50.0, m["max_transient_um"]
    assert all(v <= TWO_RESOLUTIONS_UM for v in (m["steady_rms_um"]["ex"], m["steady_rms_um"]["ey"], m["steady_rms_um"]["contour"])), m
