"""``hil regress`` failing: a figure pushed outside its tolerance (here: a golden file whose case V
right-corner x error is 1.5 x the true one, through ``--golden DIR``) fails the run with that figure
named, in the summary, the report and the JUnit file; the case runs on a Dask worker and the
report says which."""
import json
import shutil
import subprocess
import sys
from xml.etree import ElementTree as ET

import pytest

from experiments.suites import GOLDEN_DIR

pytestmark = pytest.mark.hil


def test_a_figure_outside_its_tolerance_fails_hil_regress_naming_it(tmp_path):
    golden = tmp_path / "golden"
    golden.mkdir()
    shutil.copy(GOLDEN_DIR / "paper1.json", golden / "paper1.json")
    g = json.loads((golden / "paper1.json").read_text())
    g["cases"]["V"]["right.ex"]["value"] *= 1.5                 # the test-only override
    (golden / "paper1.json").write_text(json.dumps(g))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "hiltools", "regress", "--rig", "cnc-virtual", "--suite", "paper1",
                        "--case", "V", "--workers", "1", "--golden", str(golden), "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stdout + r.stderr[-2000:]
    assert "paper1 V: FAIL (right.ex:" in r.stdout and "FAILED: 0 of 1 cases" in r.stdout
    root = ET.parse(out / "junit.xml").getroot()
    fail = root.find("./testsuite[@name='paper1']/testcase[@name='V']/failure")
    assert fail is not None and fail.get("message").startswith("right.ex:") and "right.ey" not in fail.get("message")
    md = (out / "report.md").read_text()
    assert "**FAILED**" in md and "| right.ex |" in md and "**FAIL**" in md
    assert "dask worker tcp://" in md                          # where the case ran
    assert (out / "plots" / "paper1_V.png").stat().st_size > 20_000


def test_bad_usage_is_refused_before_anything_runs(tmp_path, capsys):
    from experiments.regress import main
    for args, msg in ((["--suite", "paper9"], "no regression suite 'paper9'; known: paper1, paper1-smooth, paper2, paper3"),
                      (["--case", "XXV"], "--case XXV: not a case"),
                      (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "exclude each other")):
        rc = main(["--rig", "cnc-virtual", "--out", str(tmp_path / "o"), *args])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err, (args, err)
    assert not (tmp_path / "o").exists()
