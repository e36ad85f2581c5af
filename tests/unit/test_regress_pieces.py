"""The regression suites' pieces without a run: which suite runs on which rig, how a figure is
judged against its golden value, and the JUnit file a CI server reads."""
from xml.etree import ElementTree as ET

import pytest

from experiments.regress import write_junit, write_markdown
from experiments.suites import SUITES, Figure, suite
from gateway.config import load_rig


@pytest.mark.parametrize("rig, runs", [("cnc-virtual", {"paper1"}), ("cnc-milling-virtual", {"paper2"}),
                                       ("fef-virtual", {"paper3"}), ("cnc-socketcan", {"paper1", "paper2"}),
                                       ("fef-socketcan", set())])
def test_each_suite_runs_where_its_rig_has_what_it_drives(rig, runs):
    r = load_rig(rig)
    got = {n for n in SUITES.names() if suite(n).applicable(r) is None}
    assert got == runs, {n: suite(n).applicable(r) for n in SUITES.names()}


def test_every_suite_has_a_golden_file_for_each_of_its_cases():
    for n in SUITES.names():
        s = suite(n)
        assert set(s.golden()) == set(s.cases), n


def test_a_figure_is_judged_against_its_golden_value_by_the_suites_tolerance():
    s = suite("paper2")
    m = {"corners": {"right": {"ex": 10.0, "ey": 5.0, "contour": 3.0, "force_error_N": 4.0, "model_force_error_N": 2.0}},
         "steady_rms": {"force_error_N": 1.0}, "max_force_N": 31.0, "reference_feed_mm_s": 3.0, "faults": []}
    want = {"right.ex": 10.5, "right.ey": 5.0, "right.contour": 3.0, "right.force_error_N": 6.0,
            "right.model_force_error_N": None, "steady.force_error_N": 1.0, "max_force_N": 31.0}
    figs = {f.name: f for f in s.compare("I", m, want)}
    assert figs["right.ex"].ok is True and figs["right.ex"].tolerance == pytest.approx(0.5 + 0.1 * 10.5)
    assert figs["right.force_error_N"].ok is False and "right.force_error_N: 4.0 vs golden 6.0" in figs["right.force_error_N"].describe()
    assert figs["right.model_force_error_N"].ok is False                # a value where the golden has none
    assert figs["reference_feed_mm_s"].ok is False and "has no golden value" in figs["reference_feed_mm_s"].describe()
    stopped = dict(m, faults=["force_limit"])                            # a run the interlock stopped: no steady state
    assert {f.name: f.ok for f in s.compare("I", stopped, want)}["steady.force_error_N"] is None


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
