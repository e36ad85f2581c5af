"""Paper III through the gateway: dash lines with the HMPC and the HGTC (lockstep, three processes).

The HMPC uses the suite's small explicit MPC (``hil build empc --points-per-axis 3
--validation-points 200 --train-scale 0.2``, ~25 s, the same one tests/unit/test_paper3_empc.py
builds); the full artifact's runs are quoted in docs/paper3-gateway.md. The cases, figures and tolerances are
the suite ``experiments.suites.Paper3`` (what ``hil regress`` runs); the figures are compared with
``experiments/golden/paper3.json`` (derived from measured spread by ``hil build golden``).
"""
from concurrent.futures import ThreadPoolExecutor

import pytest

from experiments.paper3.run import DashSpec, run
from experiments.suites import Context, suite

pytestmark = pytest.mark.hil
SUITE = suite("paper3")
BAND_MM = (0.6, 0.75)                 # Paper III: 0.6-0.7 mm; the band for the 0.609 mm nozzle


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    prepared = SUITE.prepare(Context(SUITE.default_rig))           # the suite's small explicit MPC
    # two at a time (each its own three processes and private bus; lockstep, so the figures do not
    # depend on it): ~40 s instead of ~70 s here
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {c: pool.submit(SUITE.run_case, c, Context(SUITE.default_rig, prepared=prepared)) for c in SUITE.cases}
        return {c: f.result() for c, f in futures.items()}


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


def test_figures_match_the_golden_file(runs):
    from .helpers import check_golden
    check_golden(SUITE, runs)


def test_a_rig_without_the_pmac_is_refused_before_anything_starts():
    with pytest.raises(ValueError, match="lacks pmac"):
        run(DashSpec(None, "hgtc", rig="cnc-virtual"))
