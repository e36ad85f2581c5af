"""The package's golden files (experiments/golden, written by ``hil build golden``): every figure has a
tolerance and the reason for it, derived from measured spread, and the tolerances are tight enough
to catch what the suites must catch: a 10 % change of any deterministic Paper I figure and a
0.02 mm shift of any Paper III dash's mean thickness fail their suite (a test-only perturbation of
the golden value, judged as ``hil regress`` judges a run)."""
import json

import pytest

from experiments import numerics
from experiments.suites import SUITES, Golden, suite

FILES = {n: json.loads(suite(n).golden_path().read_text()) for n in SUITES.names()}


@pytest.mark.parametrize("name", SUITES.names())
def test_every_golden_figure_has_a_tolerance_with_its_reason_from_measured_spread(name):
    f = FILES[name]
    draws = f["derived"]["draws"]
    assert {"native", "other"} <= set(draws) and len([d for d in draws if d in numerics.CONFIGS]) >= 2, draws
    assert set(f["cases"]) == set(suite(name).cases)
    for case, figs in f["cases"].items():
        assert figs, case
        for key, g in figs.items():
            assert g["value"] is not None and g["tolerance"] is not None and g["tolerance"] >= 0, (case, key, g)
            assert g["why"].startswith(("deterministic over the draws; ", "moves with the rounding; ")) and "(the largest of: " in g["why"], g
            assert len(g["draws"]) >= 2, (case, key)
            lo, hi = min(g["draws"].values()), max(g["draws"].values())
            assert g["value"] - g["tolerance"] <= lo and hi <= g["value"] + g["tolerance"], (case, key, g)


def _fails(s, case, key, value) -> bool:
    want = s.golden()[case]
    got = {k: g.value for k, g in want.items()}
    got[key] = value
    return any(f.ok is False and f.name == key for f in s.judge(got, want))


def test_the_golden_values_pass_their_own_comparison():
    for n in SUITES.names():
        s = suite(n)
        for case, want in s.golden().items():
            assert not [f for f in s.judge({k: g.value for k, g in want.items()}, want) if f.ok is False], (n, case)


def test_a_10_percent_change_of_any_deterministic_paper1_figure_fails():
    s = suite("paper1")
    checked = 0
    for case, figs in s.golden().items():
        for key, g in figs.items():
            if not g.why.startswith("deterministic") or g.value == 0:
                continue
            for factor in (0.9, 1.1):
                assert _fails(s, case, key, g.value * factor), (case, key, g)
            checked += 1
    assert checked > 200                # nearly all of Paper I's 220 figures are deterministic


def test_a_0_02_mm_shift_of_any_paper3_dash_mean_fails():
    s = suite("paper3")
    checked = 0
    for case, figs in s.golden().items():
        for key, g in figs.items():
            if key.endswith("thickness_mean_mm"):
                for shift in (-0.02, 0.02):
                    assert _fails(s, case, key, g.value + shift), (case, key, g)
                checked += 1
    assert checked == 15                 # five cases, three dashes each


def test_a_case_of_another_emphasis_or_law_fails_the_golden_figures():
    """The golden files tell the controllers apart: Paper II's case I (axes weighed) against IX
    (force weighed), hierarchical against decentralized at matched emphasis (IX and XVI), the
    decentralized law at q_b 1 against 0.2 (XIV and XVI: told apart by its two steady force
    errors only, not its corner figures, whose spread over 8 phases is wider: the corner medians
    cannot see a 5x change of q_b there), Paper III's HMPC against the HGTC on one paste, each by
    at least 3 figures but XIV/XVI by 2. (VII and IX are not told apart: their families'
    figures are within each other's spread, q/q_b 1 and 5 being alike in mm: docs/paper2.md.)"""
    for name, pairs in (("paper2", (("I", "IX"), ("IX", "I"), ("IX", "XVI"), ("XVI", "IX"),
                                   ("XIV", "XVI"), ("XVI", "XIV"))),
                        ("paper3", (("hmpc-gypsum", "hgtc-gypsum"), ("hgtc-alumina", "hmpc-alumina")))):
        s = suite(name)
        g = s.golden()
        for case, other in pairs:
            got = {k: v.value for k, v in g[other].items()}
            bad = [f.name for f in s.judge(got, g[case]) if f.ok is False]
            assert len(bad) >= (2 if {case, other} == {"XIV", "XVI"} else 3), (name, case, other, bad)


def test_a_golden_entry_without_a_tolerance_is_not_judged():
    assert Golden(1.0, None).tolerance is None
    got = suite("paper1").judge({"x": 5.0}, {"x": Golden(1.0, None)})
    assert got[0].ok is None
