"""A lab's own controller, outside the repository (docs/tutorial-controller.md, run as written):
``hil control new`` writes the package the tutorial shows, its test passes, its entry point makes
``hil control NAME`` find it, and it holds the virtual CNC's axes through the gateway."""
import re
import time
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hiltools import records

from .helpers import run_three

pytestmark = pytest.mark.hil
TUTORIAL = Path(__file__).resolve().parents[2] / "docs" / "tutorial-controller.md"


def tutorial_files() -> dict[str, str]:
    """The files the tutorial shows: each fenced block after a ``<!-- file: PATH -->`` line."""
    text = TUTORIAL.read_text()
    return {m.group(1): m.group(2) for m in re.finditer(r"<!-- file: (\S+) -->\n```\w*\n(.*?)```\n", text, re.S)}


def register(site: Path, package: str, entry_points: str) -> None:
    """What ``pip install -e`` leaves for the package's entry points: a dist-info on the path."""
    d = site / f"{package}-0.1.0.dist-info"
    d.mkdir(parents=True)
    (d / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {package}\nVersion: 0.1.0\n")
    (d / "entry_points.txt").write_text(entry_points)


def hil(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "hiltools", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


@pytest.fixture
def lab(tmp_path, monkeypatch):
    """The tutorial's package written by ``hil control new``, on PYTHONPATH with its entry point."""
    out = tmp_path / "mylab"
    r = hil("control", "new", "my-hold", "--package", "mylab", "--out", str(out))
    assert r.returncode == 0, r.stderr
    site = tmp_path / "site"
    register(site, "mylab", '[hil.controllers]\nmy-hold = mylab.my_hold:MyHold\n')
    monkeypatch.setenv("PYTHONPATH", f"{out}:{site}")
    return out


def test_the_tutorial_shows_what_hil_control_new_writes(lab):
    shown = tutorial_files()
    written = {str(p.relative_to(lab)): p.read_text() for p in lab.rglob("*") if p.is_file()}
    assert set(shown) == set(written) and len(shown) == 4
    for rel, text in written.items():
        assert shown[rel] == text, f"docs/tutorial-controller.md shows another {rel} than hil control new writes"
    pyproject = shown["pyproject.toml"]
    assert '[project.entry-points."hil.controllers"]' in pyproject and 'my-hold = "mylab.my_hold:MyHold"' in pyproject


def test_its_own_test_passes_and_hil_control_finds_it(lab):
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"], cwd=lab,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "3 passed" in r.stdout, r.stdout + r.stderr
    r = hil("control", "my-hold", "--help")
    assert r.returncode == 0 and "kp_V_per_mm" in r.stdout and "[V/mm]" in r.stdout, r.stdout + r.stderr
    r = hil("control", "my-hold", "--rig", "cnc-virtual", "--set", "kp_V_per_mm=-1")
    assert r.returncode == 2 and "kp_V_per_mm" in r.stderr and "minimum" in r.stderr, r.stderr


def test_it_holds_the_virtual_cnc_through_the_gateway(lab, tmp_path):
    out, rec = run_three(tmp_path, "hold", controller="my-hold", settings=["offset_mm=0.2"], duration=1.0)
    assert out["faults"] == [], out
    r = records.load(rec)
    x = r["signals"][:, r["signal_names"].index("x_mm")]
    y = r["signals"][:, r["signal_names"].index("y_mm")]
    assert len(x) == 1000
    # each axis settles at its start + 0.2 mm (within 20 um: kp = 20 V/mm against the axes' friction)
    for pos in (x, y):
        assert abs(pos[-100:].mean() - (pos[0] + 0.2)) < 0.02, (pos[0], pos[-100:].mean())
        assert np.ptp(pos[-100:]) < 0.01
    u = r["applied"]
    assert np.all(np.abs(u) <= 10.0)


def test_a_name_or_folder_it_cannot_take_is_refused_and_nothing_is_written(tmp_path):
    r = hil("control", "new", "My Hold", "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "lower-case" in r.stderr and not (tmp_path / "a").exists()
    r = hil("control", "new", "hold", "--package", "gateway", "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "this project's packages" in r.stderr and not (tmp_path / "b").exists()
    (tmp_path / "c" / "mylab").mkdir(parents=True)
    (tmp_path / "c" / "mylab" / "hold.py").write_text("mine")
    r = hil("control", "new", "hold", "--out", str(tmp_path / "c"))
    assert r.returncode == 2 and "exist" in r.stderr
    assert [p.name for p in (tmp_path / "c").rglob("*")] == ["mylab", "hold.py"]
    assert (tmp_path / "c" / "mylab" / "hold.py").read_text() == "mine"


def test_an_entry_point_cannot_take_a_built_in_name_and_says_so(tmp_path, monkeypatch):
    site = tmp_path / "site"
    register(site, "rogue", '[hil.controllers]\npid = rogue:Pid\n')
    monkeypatch.setenv("PYTHONPATH", str(site))
    r = hil("control", "pid", "--help")
    assert r.returncode == 0 and "settings of pid" in r.stdout and "kp" in r.stdout      # the built-in keeps its name
    assert "warning" in r.stderr and "'pid'" in r.stderr and "registered already" in r.stderr, r.stderr


def test_a_labs_experiment_is_one_module_and_one_entry_point(tmp_path, monkeypatch):
    pkg = tmp_path / "labexp"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "hello.py").write_text(
        'from experiments.registry import Experiment\n\n\n'
        'class Hello(Experiment):\n'
        '    """Says hello from a lab\'s own package"""\n'
        '    verb, name = "run", "hello"\n\n'
        '    def add_arguments(self, p):\n'
        '        p.add_argument("--who", default="lab")\n\n'
        '    def main(self, args):\n'
        '        print(f"hello from the {args.who}")\n'
        '        return 0\n')
    register(tmp_path / "site", "labexp", "[hil.experiments]\nhello = labexp.hello:Hello\n")
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}:{tmp_path / 'site'}")
    r = hil("run", "hello", "--who", "bench")
    assert r.returncode == 0 and r.stdout.strip() == "hello from the bench", r.stdout + r.stderr
    r = hil("run", "--help")
    assert "Says hello from a lab's own package" in r.stdout


def test_a_labs_interlock_by_entry_point_stops_the_gateways_outputs(tmp_path, monkeypatch):
    """The lab's ``excursion`` interlock (tests/data/labsafety) named by an entry point of group
    ``hil.interlocks``: the gateway process loads it with the rig and latches it in the sample the
    axis leaves its band."""
    from gateway.config import rig_path
    rig = tmp_path / "lab-cnc.toml"
    rig.write_text(rig_path("cnc-virtual").read_text() + '\n[safety.band]\nkind = "excursion"\ninput = "x"\nmax_mm = 0.3\n')
    register(tmp_path / "site", "labsafety", "[hil.interlocks]\nexcursion = labsafety.excursion\n")
    paths = [str(Path(__file__).resolve().parents[1] / "data"), str(tmp_path / "site")]
    monkeypatch.setenv("PYTHONPATH", ":".join(paths))
    for p in paths:                          # (the test reads the rig too, for its private bus)
        monkeypatch.syspath_prepend(p)
    from gateway.safety import FAULT_BITS, INTERLOCKS, supervisor
    monkeypatch.setattr(supervisor, "_entry_points_loaded", False)
    try:
        out, rec = run_three(tmp_path, "band", rig=str(rig), settings=["amplitude_mm=0.5", "frequency_hz=2"], duration=1.0)
    finally:
        INTERLOCKS.pop("excursion", None)
        FAULT_BITS.pop("excursion", None)
        sys.modules.pop("labsafety.excursion", None)
    assert out["faults"] == ["excursion"], out["faults"]
    r = records.load(rec)
    x = r["signals"][:, r["signal_names"].index("x_mm")]
    trip = next(e for e in r["events"] if e["kind"] == "excursion")
    k = int(np.argmax(np.abs(x - x[0]) > 0.3))
    assert trip["k"] == r["k"][k] and trip["latched"]
    assert np.all(r["applied"][k:] == 0.0)                  # every output safe from that sample on
    assert r["fault_bits"]["excursion"] == 1 << 11 and np.all(r["faults"][k:] & (1 << 11))   # the record says its bit
    assert records.summary(rec)["faults_seen"] == ["excursion"]


BROKEN = '''
from controllers.base import Controller


class Typo(Controller):
    """Returns {"ux": ...}: a name the rig has not (u_x)."""
    name = "typo"

    def step(self, sample):
        return {"ux": 0.1, "u_y": 0.0}


class Raises(Controller):
    """Reads a signal the rig has not, at sample 0."""
    name = "raises"

    def step(self, sample):
        return {"u_x": sample["x"], "u_y": 0.0}
'''


@pytest.mark.parametrize("name, says", [("typo", "'ux'"), ("raises", "KeyError: 'x'")])
def test_a_broken_controller_is_a_controller_error_and_both_exit_1(tmp_path, monkeypatch, name, says):
    """A controller that names an output the rig has not, or whose step raises, ends in a
    ``controller_error`` fault (every output safe), the gateway exits 1, and ``hil control`` exits
    1 saying what failed, where, and the rig's valid names."""
    from hiltools import launch

    from .helpers import session
    pkg = tmp_path / "brokenlab"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "broken.py").write_text(BROKEN)
    site = tmp_path / "site"
    register(site, "brokenlab", "[hil.controllers]\ntypo = brokenlab.broken:Typo\nraises = brokenlab.broken:Raises\n")
    monkeypatch.setenv("PYTHONPATH", f"{tmp_path}:{site}")
    cfg, over = session("cnc-virtual")
    rec = str(tmp_path / "broken.h5")
    procs = []
    try:
        procs.append(launch.start_virtual(cfg, "cnc-virtual", over))
        gw = launch.start_gateway("cnc-virtual", over, "lockstep", rec, 0.5)
        procs.append(gw)
        ctl = launch.start_controller(name, "cnc-virtual", over, [])
        procs.append(ctl)
        assert ctl.popen.wait(60) == 1
        assert gw.popen.wait(60) == 1, "".join(gw.errors)
        time.sleep(0.1)
    finally:
        for p in reversed(procs):
            p.stop()
    err = "".join(ctl.errors)
    assert says in err and "controller_error" in err and "Traceback" not in err, err
    assert "outputs: u_x, u_y" in err, err
    assert ("broken.py:18, in step" in err) == (name == "raises"), err     # the controller's own line, where it has one
    assert gw.last_json()["faults"] == ["controller_error"]
    r = records.load(rec)
    ev = [e for e in r["events"] if e["kind"] == "controller_error"]
    assert len(ev) == 1 and says in ev[0]["detail"] and ev[0]["k"] <= 1
    assert np.all(r["applied"] == 0.0)                              # nothing it asked for was applied
