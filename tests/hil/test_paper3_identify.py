"""``hil identify paste`` through the gateway (lockstep, three processes): every paste preset's
bulk-velocity line recovered within 3 % (Paper III's procedure: ram-velocity control at constant
speeds, the steady force at each), with the load cell's 7 N resolution and noise on."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from virtual_hw.extruder import PASTES



@pytest.mark.parametrize("paste", sorted(PASTES))
def test_identify_paste_recovers_the_preset_line(paste):
    r = subprocess.run([sys.executable, "-m", "gateway.cli", "identify", "paste", "--rig", "fef-virtual",
                        "--set", f'devices.fef.paste="{paste}"', "--json"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    pp = PASTES[paste]
    assert res["slope_um_s_per_N"] == pytest.approx(pp.slope_um_s_per_N, rel=0.03), res
    assert res["offset_um_s"] == pytest.approx(pp.offset_um_s, rel=0.03), res
    assert res["r2"] > 0.999 and len(res["points"]) >= 3 and res["unsteady_points"] == 0
    assert all(p["force_N"] < 700 for p in res["points"])


def test_identify_paste_refuses_a_rig_without_a_ram():
    r = subprocess.run([sys.executable, "-m", "gateway.cli", "identify", "paste", "--rig", "cnc-virtual"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs a fef rig" in r.stderr and "this rig lacks ram (encoder)" in r.stderr
