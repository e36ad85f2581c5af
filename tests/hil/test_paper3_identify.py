"""``hil identify paste`` through the gateway (lockstep, three processes): the paste presets'
bulk-velocity lines recovered within 3 % (Paper III's procedure: ram-velocity control at constant
speeds, the steady force at each), with the load cell's 7 N resolution and noise on.

Three presets run here (each ~40 s of lockstep samples, mostly waiting for the force to be steady;
all six would add ~5 minutes to the suite): the rig's own Gypsum run paste, Alumina 45 % (the
stiffest line; its 250 N probe is below where it flows, so the probe moves up), and Gypsum 25 %
(the flattest Gypsum line, the hardest to hit within 3 %). docs/paper3-offline.md's table has all six from
``hil identify paste``."""
from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from virtual_hw.extruder import PASTES



def identify(paste: str) -> tuple[int, str, str]:
    r = subprocess.run([sys.executable, "-m", "hiltools", "identify", "paste", "--rig", "fef-virtual", "--points", "3",
                        "--set", f'devices.fef.paste="{paste}"', "--json"], capture_output=True, text=True, timeout=900)
    return r.returncode, r.stdout, r.stderr


TESTED = ("gypsum-run", "alumina45", "gypsum25")


@pytest.fixture(scope="module")
def identified():
    """The presets identified side by side (each its own three processes and private bus)."""
    with ThreadPoolExecutor(max_workers=len(TESTED)) as pool:
        return dict(zip(TESTED, pool.map(identify, TESTED)))


@pytest.mark.parametrize("paste", TESTED)
def test_identify_paste_recovers_the_preset_line(identified, paste):
    rc, out, err = identified[paste]
    assert rc == 0, err[-2000:]
    res = json.loads(out)
    pp = PASTES[paste]
    assert res["slope_um_s_per_N"] == pytest.approx(pp.slope_um_s_per_N, rel=0.03), res
    assert res["offset_um_s"] == pytest.approx(pp.offset_um_s, rel=0.03), res
    assert res["r2"] > 0.999 and len(res["points"]) == 3 and res["unsteady_points"] == 0
    assert all(p["force_N"] < 720 for p in res["points"])              # the machine limit is 800 N


def test_identify_paste_refuses_a_rig_without_a_ram():
    r = subprocess.run([sys.executable, "-m", "hiltools", "identify", "paste", "--rig", "cnc-virtual"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs a fef rig" in r.stderr and "this rig lacks ram (encoder)" in r.stderr
