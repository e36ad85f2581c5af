"""Paper III through the gateway: dash lines with the HMPC and the HGTC (lockstep, three processes).

The HMPC uses the suite's small explicit MPC (``hil build empc --points-per-axis 3
--validation-points 200 --train-scale 0.2``, ~25 s, the same one tests/unit/test_paper3_empc.py
builds); the full artifact's runs are quoted in the README. The figures are compared with a golden
file (``golden/paper3_dashline.json``); regenerate it deliberately with ``HIL_UPDATE_GOLDEN=1 make test``.
"""
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from experiments.dashline import DashSpec, run

pytestmark = pytest.mark.hil
GOLDEN = Path(__file__).with_name("golden") / "paper3_dashline.json"
SMALL = ["--points-per-axis", "3", "--validation-points", "200", "--train-scale", "0.2"]
SMALL_SETS = ("empc_points_per_axis=3", "empc_validation_points=200", "empc_train_scale=0.2")
BAND_MM = (0.6, 0.75)                 # Paper III: 0.6-0.7 mm; the band for the 0.609 mm nozzle
BUBBLE = ("devices.fef.bubbles.times_s=[3.0]", "devices.fef.bubbles.sizes_N=[60.0]")   # in the second dash
REL_TOL, ABS_TOL = 0.10, {"N": 10.0, "mm": 0.02, "s": 0.03}


@pytest.fixture(scope="module")
def runs():
    r = subprocess.run([sys.executable, "-m", "experiments", "build", "empc", *SMALL, "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    cases = {
        "hmpc-gypsum": DashSpec("gypsum-run", "hmpc", sets=SMALL_SETS),
        "hmpc-alumina": DashSpec("alumina60-run", "hmpc", sets=SMALL_SETS),
        "hgtc-gypsum": DashSpec("gypsum-run", "hgtc"),
        "hgtc-alumina": DashSpec("alumina60-run", "hgtc"),
        "hmpc-gypsum-bubble": DashSpec("gypsum-run", "hmpc", sets=SMALL_SETS + BUBBLE),
    }
    # two at a time (each its own three processes and private bus; lockstep, so the figures do not
    # depend on it): ~40 s instead of ~70 s here
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {k: pool.submit(run, s) for k, s in cases.items()}
        return {k: f.result() for k, f in futures.items()}


def test_hmpc_prints_every_dash_in_the_band_on_both_pastes(runs):
    for case in ("hmpc-gypsum", "hmpc-alumina"):
        m = runs[case]
        assert m["faults"] == [] and len(m["dashes"]) == 3, (case, m["faults"])
        for d in m["dashes"]:
            assert BAND_MM[0] <= d["thickness_mm"]["mean"] <= BAND_MM[1], (case, d)
        # the ram reaches 3.33 mm/s at 10 V, the network's domain stops at 3.30: clamped, counted, rare
        assert m["controller_stats"]["clamped_inputs"] < 0.01 * m["samples"], m["controller_stats"]


def test_hgtc_tuned_on_gypsum_overshoots_on_alumina_and_spreads_more(runs):
    g, a, h = runs["hgtc-gypsum"], runs["hgtc-alumina"], runs["hmpc-alumina"]
    assert g["summary"]["force_overshoot_N"] < 7.0              # on the paste it was tuned on: none
    assert a["summary"]["force_overshoot_N"] > 100.0            # Paper III: ~150 N
    assert a["summary"]["thickness_mm"]["spread"] > h["summary"]["thickness_mm"]["spread"]
    assert a["faults"] == [] and g["faults"] == []


def test_hmpc_recovers_from_a_bubble_release(runs):
    m = runs["hmpc-gypsum-bubble"]
    d = m["dashes"][1]
    assert "bubble_at_s" in d and d["bubble_recovery_s"] is not None and d["bubble_recovery_s"] <= 0.3, d
    assert m["faults"] == []
    for x in m["dashes"]:                  # the dash means stay in the band, the bubble's included
        assert BAND_MM[0] <= x["thickness_mm"]["mean"] <= BAND_MM[1], x
    # lockstep: up to the release the run is the one without it, sample for sample
    assert m["dashes"][0] == runs["hmpc-gypsum"]["dashes"][0]


def figures(m: dict) -> dict:
    f = {}
    for d in m["dashes"]:
        i = d["dash"]
        for k, v in d.get("thickness_mm", {}).items():
            f[f"dash{i}.thickness_{k}_mm"] = v
        for k in ("force_overshoot_N", "time_to_force_s", "start_delay_s", "stop_delay_s", "bubble_recovery_s"):
            if d.get(k) is not None:
                f[f"dash{i}.{k}"] = d[k]
    return f


def test_figures_match_the_golden_file(runs):
    from .helpers import check_golden
    check_golden(GOLDEN, {c: figures(m) for c, m in runs.items()}, {"relative": REL_TOL, "absolute": ABS_TOL},
                 lambda c, key, v: ABS_TOL[key.rsplit("_", 1)[-1]] + REL_TOL * abs(v))


def test_a_rig_without_the_pmac_is_refused_before_anything_starts():
    with pytest.raises(ValueError, match="lacks pmac"):
        run(DashSpec(None, "hgtc", rig="cnc-virtual"))
