"""The regression suites' pieces without a run: which suite runs on which rig, how a figure is
judged against its golden value, and the JUnit file a CI server reads."""
from xml.etree import ElementTree as ET

import pytest

from experiments.regress import _plots, _preparation_failed, write_junit, write_markdown
from experiments.suites import SUITES, Figure, Golden, suite
from gateway.config import load_rig


@pytest.mark.parametrize("rig, runs", [("cnc-virtual", {"paper1", "paper1-smooth"}), ("cnc-milling-virtual", {"paper2"}),
                                       ("fef-virtual", {"paper3"}), ("cnc-socketcan", {"paper1", "paper1-smooth", "paper2"}),
                                       ("fef-socketcan", set())])
def test_each_suite_runs_where_its_rig_has_what_it_drives(rig, runs):
    r = load_rig(rig)
    got = {n for n in SUITES.names() if suite(n).applicable(r) is None}
    assert got == runs, {n: suite(n).applicable(r) for n in SUITES.names()}


def test_every_suite_has_a_golden_file_for_each_of_its_cases():
    for n in SUITES.names():
        s = suite(n)
        assert set(s.golden()) == set(s.cases), n


def test_a_figure_is_judged_against_its_golden_value_by_the_golden_files_tolerance():
    s = suite("paper2")
    m = {"corners": {"right": {"ex": 10.0, "ey": 5.0, "contour": 3.0, "force_error_N": 4.0, "model_force_error_N": 2.0}},
         "steady_rms": {k: 1.0 for k in s.STEADY}, "max_force_N": 31.0, "reference_feed_mm_s": 3.0, "faults": []}
    want = {"right.ex": Golden(10.5, 0.6, "measured"), "right.ey": Golden(5.0, 0.1), "right.contour": Golden(3.0, 0.1),
            "right.force_error_N": Golden(6.0, 1.0), "right.model_force_error_N": Golden(None, None),
            "steady.force_error_N": Golden(1.0, 0.1), "max_force_N": Golden(31.0, 1.0)}
    figs = {f.name: f for f in s.compare("I", m, want)}
    assert figs["right.ex"].ok is True and figs["right.ex"].tolerance == 0.6
    assert figs["right.force_error_N"].ok is False and "right.force_error_N: 4.0 vs golden 6.0" in figs["right.force_error_N"].describe()
    assert figs["right.model_force_error_N"].ok is False                # a value where the golden has none
    assert figs["reference_feed_mm_s"].ok is False and "has no golden value" in figs["reference_feed_mm_s"].describe()
    stopped = dict(m, faults=["force_limit"])                            # a run the interlock stopped: no steady state
    assert {f.name: f.ok for f in s.compare("I", stopped, want)}["steady.force_error_N"] is None


def test_a_bare_number_in_a_golden_file_is_judged_by_the_suites_default_rule(tmp_path):
    import json
    s = suite("paper2")
    (tmp_path / "paper2.json").write_text(json.dumps({"cases": {"I": {"right.ex": 10.5, "trips": 0}}}))
    g = s.golden(tmp_path)["I"]
    assert g["right.ex"].tolerance == pytest.approx(0.5 + 0.1 * 10.5) and "not measured" in g["right.ex"].why
    assert g["trips"].tolerance == 0.0


def _phase_run(force, faults=()):
    return {"size_mm": 4.0, "faults": list(faults), "figures": {
        "right.ex": 5.0 + force, "right.ey": 1.0, "right.contour": 2.0, "right.force_error_N": force,
        "right.model_force_error_N": force, "max_force_N": 30.0 + force,
        **{f"steady.{k}": (99.0 if faults else 1.0) for k in suite("paper2").STEADY}}}


def test_paper2_figures_are_statistics_over_the_corner_phases():
    """The medians, the force's range and the trips of a family of runs; every statistic leaves out
    the runs the interlock stopped (their axes stand, their force is the trip), the trips count them."""
    s = suite("paper2")
    runs = [_phase_run(f) for f in (2.0, 4.0, 6.0, 8.0)] + [_phase_run(75.0, ["force_limit"])]
    m = {"phase_runs": runs, "reference_feed_mm_s": 3.01, "faults": []}
    f = s.figures(m)
    assert f["right.force_error_N.median"] == 5.0 and f["right.ex.median"] == 10.0       # the 4 that ran
    assert f["steady.ex_um.median"] == 1.0                                               # the stopped run's 99 left out
    assert (f["right.force_error_N.min"], f["right.force_error_N.max"], f["max_force_N.max"]) == (2.0, 8.0, 38.0)
    every_run_stopped = s.figures({"phase_runs": [_phase_run(75.0, ["force_limit"])] * 2, "reference_feed_mm_s": 3.0})
    assert every_run_stopped["right.force_error_N.max"] is None and every_run_stopped["trips"] == 2
    assert f["trips"] == 1 and f["reference_feed_mm_s"] == 3.01
    se = s.standard_errors(m)
    import numpy as np
    assert se["right.ex.median"] == pytest.approx(1.2533 * np.std([7, 9, 11, 13], ddof=1) / 2, abs=1e-5)


def test_a_derived_tolerance_is_the_largest_of_the_spread_the_standard_error_and_the_floor():
    s1, s2 = suite("paper1"), suite("paper2")
    tol, why = s1.derive_tolerance("right.ex", 50.0, 0.0, None)
    assert tol == pytest.approx(0.501) and why.startswith("deterministic over the draws; the floor, 1 % + 0.001 um")
    tol, why = s2.derive_tolerance("right.force_error_N.median", 17.0, 1.5, 0.6)
    assert tol == pytest.approx(3.0) and why.startswith("moves with the rounding; 2 x its range over the draws, 1.5")
    tol, why = s2.derive_tolerance("right.force_error_N.median", 17.0, 0.2, 2.0)
    assert tol == pytest.approx(4.5 * 2.0) and "4.5 standard errors of the median over the corner phases, 4.5 x 2" in why


def test_the_junit_file_names_the_failed_figure_and_the_skipped_suite(tmp_path):
    res = {"rig": "cnc-virtual", "rig_arg": "cnc-virtual", "virtual": True, "mode": "lockstep", "software_version": "0.1.0",
           "started": "2026-12-12T00:00:00+00:00", "overrides": [], "golden_dir": "(the package's)", "wall_s": 3.0,
           "cases_run": 2, "cases_failed": 1, "suites_skipped": ["paper3"], "passed": False, "ran_on": "this host",
           "suites": {"paper1": {"title": "Paper I", "skipped": None, "prepared": {}, "cases": {
               "I": {"passed": True, "error": None, "where": "here", "wall_s": 1.0, "record": "r/I.h5", "failed": [],
                     "figures": [Figure("right.ex", 1.0, 1.0, 0.15, True).__dict__]},
               "V": {"passed": False, "error": None, "where": "there", "wall_s": 2.0, "record": "r/V.h5",
                     "failed": ["right.ex: 71.0 vs golden 106.5 (tolerance 10.7)"],
                     "figures": [Figure("right.ex", 71.0, 106.5, 10.7, False).__dict__]}}},
               "paper3": {"title": "Paper III", "skipped": "no ram", "prepared": None, "cases": {}}}}
    write_junit(res, tmp_path / "junit.xml")
    root = ET.parse(tmp_path / "junit.xml").getroot()
    assert (root.get("tests"), root.get("failures"), root.get("skipped")) == ("3", "1", "1")
    assert root.find(".//testcase[@name='V']/failure").get("message").startswith("right.ex: 71.0 vs golden 106.5")
    assert root.find(".//testcase[@name='I']/failure") is None
    assert root.find(".//testcase[@name='paper3']/skipped").get("message") == "no ram"
    write_markdown(res, tmp_path / "report.md")
    md = (tmp_path / "report.md").read_text()
    assert "**FAILED**: 1 of 2 cases passed" in md and "| right.ex | 71 | 106.5 | 10.7 | **FAIL** |" in md
    assert "Skipped: no ram." in md


def test_a_suite_whose_preparation_failed_still_gets_its_report_and_junit_file(tmp_path):
    """Its cases ran nothing and wrote no record: the plots, the report and the JUnit file say so
    (before, the missing record stopped the report with a KeyError and no file was written)."""
    sr = {"title": "Paper II", "skipped": None, "prepared": None, "cases": {}}
    _preparation_failed(sr, ["I", "IX"], RuntimeError("identification: the dynamometer did not answer"), None)
    res = {"rig": "cnc-milling-virtual", "rig_arg": "cnc-milling-virtual", "virtual": True, "mode": "lockstep",
           "software_version": "0.1.0", "started": "2026-12-20T00:00:00+00:00", "overrides": [], "golden_dir": "(the package's)",
           "wall_s": 3.0, "cases_run": 2, "cases_failed": 2, "suites_skipped": [], "passed": False, "ran_on": "this host",
           "suites": {"paper2": sr}}
    _plots(res, tmp_path)
    write_junit(res, tmp_path / "junit.xml")
    write_markdown(res, tmp_path / "report.md")
    root = ET.parse(tmp_path / "junit.xml").getroot()
    assert root.get("errors") == "2" or len(root.findall(".//error")) == 2
    assert "record (none)" in root.find(".//testcase[@name='I']/system-out").text
    md = (tmp_path / "report.md").read_text()
    assert "the suite's preparation failed: identification: the dynamometer did not answer" in md
    assert "no record (it stopped before one was written)" in md


def test_hil_build_golden_refuses_mixed_draws_and_reports_moved_figures(tmp_path):
    import json
    from experiments.derive_golden import check_draws, moved
    kern = {"openblas": {"a": "Haswell"}, "numpy_simd": ["X86_V3"], "torch_cpu": "AVX2", "libm": "x"}
    for label, k, sw in (("native", kern, "1 (git a)"), ("other", dict(kern, openblas={"a": "Sandybridge"}), "1 (git b)")):
        (tmp_path / label).mkdir()
        (tmp_path / label / "numerics.json").write_text(json.dumps(k | {"software": sw}))
    draws = {"native": tmp_path / "native", "other": tmp_path / "other"}
    with pytest.raises(ValueError, match="different software"):
        check_draws(draws)
    (tmp_path / "other" / "numerics.json").write_text(json.dumps(kern | {"software": "1 (git a)", "levers": {"X": "1"}}))
    with pytest.raises(ValueError, match="other ran on the native kernels"):
        check_draws(draws)
    (tmp_path / "old").mkdir()
    (tmp_path / "new").mkdir()
    (tmp_path / "old" / "paper2.json").write_text(json.dumps({"cases": {"I": {"trips": {"value": 0, "tolerance": 0.0}}}}))
    (tmp_path / "new" / "paper2.json").write_text(json.dumps({"cases": {"I": {"trips": {"value": 1, "tolerance": 1.0}}}}))
    assert moved("paper2", tmp_path / "new", tmp_path / "old") == ["I trips: 1 vs golden 0 (tolerance 0)"]
    assert moved("paper2", tmp_path / "new", tmp_path / "nowhere") == []


def test_kept_draws_tag_the_last_machines_draws_and_refuse_a_second_tag_of_the_same_name(tmp_path):
    """``hil build golden --keep-draws TAG``: the current file's untagged draws (the last machine's)
    come back as LABEL@TAG, already tagged ones as they are, unjudged figures not at all; keeping
    again under a tag the file holds already would relabel the last machine's draws onto the kept
    ones, so it is refused; a bad tag too."""
    import json
    from experiments.derive_golden import kept_draws
    f = {"suite": "paper1", "derived": {"machine": "A"}, "cases": {"I": {
        "x": {"value": 1.0, "tolerance": 0.1, "why": "", "draws": {"native": 1.0, "other": 1.2}},
        "y": {"value": None, "tolerance": None, "why": "no draw has a judged value"}}}}
    (tmp_path / "paper1.json").write_text(json.dumps(f))
    k = kept_draws("paper1", tmp_path, "cpu-a")
    assert k["derived"] == {"machine": "A"}
    assert k["draws"] == {"native@cpu-a": {"I": {"x": (1.0, None, True)}}, "other@cpu-a": {"I": {"x": (1.2, None, True)}}}
    f["cases"]["I"]["x"]["draws"] = {"native": 1.1, "native@cpu-a": 1.0}
    (tmp_path / "paper1.json").write_text(json.dumps(f))
    assert set(kept_draws("paper1", tmp_path, "cpu-b")["draws"]) == {"native@cpu-b", "native@cpu-a"}
    with pytest.raises(ValueError, match="tagged @cpu-a already"):
        kept_draws("paper1", tmp_path, "cpu-a")
    with pytest.raises(ValueError, match="without '@'"):
        kept_draws("paper1", tmp_path, "a@b")
    assert kept_draws("paper1", tmp_path / "none", "cpu-b") is None
