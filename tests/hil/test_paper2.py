"""Paper II through the gateway: the force model identified on the virtual milling rig, then
hierarchical and decentralized runs of the diamond (lockstep, three processes each), and CAM
programs: one that stays in the cut, one with travel (the spindle and Z over CNC_SPINDLE).

Each case runs at the suite's corner phases (``Paper2.PHASES``: the right corner moved over one
tooth period), because one run's corner is chaotic: which sample and which tooth pass meet the
reversal, and whether the decentralized law's catch-up passes the 100 N interlock, move with the
last bit of the identified model, so with another CPU's rounding. What is asserted is a property
of the family: medians over the phases, every phase run where a claim is about every run.

What holds and what does not (docs/paper2.md): the axis errors rise with q/q_b, and at matched
emphasis the hierarchical controller's right-corner force error is below the decentralized one's
in every phase; the right-corner force error does *not* fall with q/q_b in the mm reading of the
weights (its medians rise, I to VII-IX); decentralized runs overshoot the tool-breakage limit at
some phases, where the interlock stops them (pinned here as the safety test it is).
Two runs beyond the suite: the force cap (not Paper II's) on the stiff corners, and the weights
read for axis errors in um with the cap, whose force trend is Paper II's (docs/paper2.md).
The cases, figures and tolerances are the suite ``experiments.suites.Paper2`` (what ``hil regress``
runs); the figures are compared with ``experiments/golden/paper2.json``, derived from measured
spread by ``hil build golden``.
"""
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from experiments.paper2.run import MillingSpec, case_spec, corner_phase_sizes, run
from experiments.suites import Context, suite

pytestmark = pytest.mark.hil
SUITE = suite("paper2")
RIG = SUITE.default_rig
HIERARCHICAL, DECENTRALIZED = ("I", "VII", "IX"), ("XIV", "XVI")


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    return SUITE.prepare(Context(RIG, workdir=str(tmp_path_factory.mktemp("millid"))))


@pytest.fixture(scope="module")
def ident(prepared):
    return prepared["identification"]


@pytest.fixture(scope="module")
def results(prepared, tmp_path_factory):
    """Every case at every corner phase (each case's runs two at a time, the cases one after
    another: two runs at a time in all)."""
    rec = tmp_path_factory.mktemp("milling")
    return {c: SUITE.run_case(c, Context(RIG, record=str(rec / f"case_{c}.h5"), prepared=prepared)) for c in SUITE.cases}


def phase(results, case, key):
    """``key`` of ``case`` over its phase runs (an axis or steady figure over the runs not stopped)."""
    return SUITE._over_phases(results[case], key)


def median(results, case, key):
    return SUITE.figures(results[case])[f"{key}.median"]


def test_identified_model(ident):
    """Eq. (18) from the dynamometer's record of 36 open-loop cuts (Paper II: 0.26 % RMS)."""
    assert ident["rms_pct"] < 0.5 and ident["max_abs_error_pct"] < 1.5, ident
    assert len(ident["points"]) == 36
    assert all(p["force_std_N"] < 0.02 * p["force_N"] + 0.05 for p in ident["points"])   # steady, open-loop cuts
    assert 2.9 < ident["feed_for_30N_at_7000rpm_0.5mm_mm_s"] < 3.1


def test_every_case_ran_at_every_corner_phase(results):
    for c, m in results.items():
        sizes = [p["size_mm"] for p in m["phase_runs"]]
        assert len(sizes) == SUITE.PHASES and sizes == sorted(sizes) and sizes[0] == 4.0, (c, sizes)


def test_axis_errors_rise_with_force_emphasis(results):
    assert median(results, "IX", "right.ex") > 3 * median(results, "I", "right.ex")
    assert median(results, "IX", "right.ey") > median(results, "I", "right.ey")
    assert median(results, "IX", "steady.ex_um") > 5 * median(results, "I", "steady.ex_um")
    for c in HIERARCHICAL:
        assert all(not p["faults"] for p in results[c]["phase_runs"]), c
        assert max(phase(results, c, "steady.force_error_N")) < 1.5, (c, phase(results, c, "steady.force_error_N"))


def test_hierarchical_force_error_below_decentralized_at_matched_emphasis(results):
    """Paper II Fig. 8: q/q_b of the hierarchical against 1/q_b of the decentralized (VII-XIV at 1,
    IX-XVI at 5): the medians by half, and every hierarchical phase below every decentralized one."""
    for h, d in (("VII", "XIV"), ("IX", "XVI")):
        fh, fd = phase(results, h, "right.force_error_N"), phase(results, d, "right.force_error_N")
        assert median(results, h, "right.force_error_N") < 0.5 * median(results, d, "right.force_error_N"), (h, fh, d, fd)
        assert max(fh) < min(fd), (h, fh, d, fd)


def test_the_force_error_does_not_fall_with_the_emphasis_in_mm(results):
    """The finding docs/paper2.md states (weights read in mm): the right-corner force error rises from
    case I to VII and IX, where Paper II reports it falling."""
    fI = median(results, "I", "right.force_error_N")
    assert median(results, "VII", "right.force_error_N") > 2 * fI and median(results, "IX", "right.force_error_N") > 2 * fI


def test_tool_breakage_interlock_is_consistent_with_the_force(results):
    """The decentralized law's right corner is violent: the x reversal saturates, the axis lags,
    then overspeeds to catch up, and the lateral force reaches 65-110 N depending on the corner's
    phase (docs/paper2.md). Whatever the run, a force past the limit latches the tool-breakage interlock
    and stops the axes, and a latched interlock saw the force past it; no hierarchical run comes
    near it."""
    for c, m in results.items():
        for p in m["phase_runs"]:
            f = p["figures"]["max_force_N"]
            assert set(p["faults"]) <= {"force_limit"}, (c, p)
            if p["faults"]:
                assert 100.0 <= f < 140.0, (c, p["size_mm"], f)
            else:
                assert f < 100.0, (c, p["size_mm"], f)
    for c in HIERARCHICAL:
        assert max(phase(results, c, "max_force_N")) < 40.0, c
    assert min(min(phase(results, c, "max_force_N")) for c in DECENTRALIZED) > 50.0     # they do cut hard


def test_the_force_cap_keeps_stiff_corners_below_the_breakage_limit(ident):
    """The force cap (not Paper II's; off in the cases above): the decentralized case XIV, whose
    right corner reaches 100-115 N at some corner phases, and case I with its weights read for
    errors in um (near-deadbeat axes) stay well below the 100 N limit, with the cap bounding a few
    commands at the corner and nothing else."""
    for spec in (MillingSpec(controller="decentralized", q_b=1.0, force_cap_N=70.0, model=ident["model"]),
                 MillingSpec(controller="hierarchical", q=1e-3, q_b=5.0, weights_unit="um", force_cap_N=70.0,
                             model=ident["model"])):
        m = run(spec)
        assert m["faults"] == [] and m["max_force_N"] < 85.0, (spec, m["max_force_N"], m["faults"])
        assert 0 < m["capped_commands"] < 100, m["capped_commands"]
        assert m["steady_rms"]["force_error_N"] < 3.5, m["steady_rms"]


def test_weights_read_in_um_with_the_force_cap(ident):
    """Paper II's weights read for axis errors in um (``--weights-unit um``) with the force cap at
    70 N (docs/paper2.md: the reading whose force trend is Paper II's, the cap that keeps its
    near-deadbeat corners off the breakage limit): over Table 1 the right-corner force error falls
    as q/q_b rises and the axes settle slower; at matched emphasis the hierarchical force error is
    below the decentralized one's; no run trips."""
    from experiments.paper2.run import case_spec
    cases = ("I", "V", "VII", "IX", "X", "XIV", "XVI")
    with ThreadPoolExecutor(max_workers=2) as pool:
        runs = dict(zip(cases, pool.map(lambda c: run(case_spec(c, ident["model"], weights_unit="um", force_cap_N=70.0)),
                                        cases)))
    f = {c: m["corners"]["right"]["force_error_N"] for c, m in runs.items()}
    assert all(m["faults"] == [] and m["max_force_N"] < 90.0 for m in runs.values()), \
        {c: (m["faults"], m["max_force_N"]) for c, m in runs.items()}
    assert f["I"] > f["V"] > f["VII"] > f["IX"] and f["IX"] < 0.25 * f["I"], f
    for h, d in (("V", "X"), ("VII", "XIV"), ("IX", "XVI")):          # q/q_b = 1/q_b = 0.1, 1, 5
        assert f[h] < 0.6 * f[d], (h, d, f)
    steady = {c: runs[c]["steady_rms"]["ex_um"] for c in ("I", "VII", "IX")}
    assert steady["I"] < steady["VII"] < steady["IX"] and steady["IX"] > 2 * steady["I"], steady


def test_figures_match_the_golden_file(results):
    """The family's figures (medians over the phases, the force's range, trips) against the golden
    file's, each within its tolerance derived from measured spread (``hil build golden``)."""
    from .helpers import check_golden
    check_golden(SUITE, results)


def test_report_from_the_runs(results, tmp_path):
    from experiments.paper2.report import write_report
    files = write_report(results, tmp_path)
    names = {f.name for f in files}
    assert {"right_corner_hierarchical.png", "right_corner_decentralized.png", "fig8_max_errors.png", "report.md"} <= names
    md = (tmp_path / "report.md").read_text()
    assert "Table 1: hierarchical" in md and "Table 2: decentralized" in md and "| XIV |" in md
    assert all((tmp_path / n).stat().st_size > 10_000 for n in names if n.endswith(".png"))


CAM = Path(__file__).parent.parent / "data"


def test_a_cam_program_runs_on_the_milling_rig(ident):
    """A CAM-style program that stays in the cut: its M3 S sets the spindle (controller and virtual
    cut), the plunge, the dwell and the tool change hold the reference, the force model sets the
    feed of every cut; the dwells are left out of the force figures."""
    m = run(MillingSpec(contour=str(CAM / "cam_slot.nc"), controller="hierarchical", q=1e-3, q_b=5.0, model=ident["model"]))
    assert m["faults"] == [] and m["spindle_rpm"] == 7000.0
    assert m["steady_rms"]["force_error_N"] < 1.5 and m["max_force_N"] < 40.0, m
    assert m["steady_rms"]["contour_um"] < 1.0


def test_a_cam_program_with_travel_runs_on_the_milling_rig(ident, tmp_path):
    """The CAM pocket (tool change, M3 S7000, rapids at Z5, plunges, a dwell, an arc, M5, M30): the
    milling controller commands the spindle and Z over CNC_SPINDLE from the program's S and Z; the
    virtual Z stage lifts the tool out of the stock for the travel (no force there), and the
    metrics leave the travel out (it passes ~1 mm from the cut contour)."""
    import numpy as np

    from hiltools.records import load

    rec = tmp_path / "pocket.h5"
    m = run(MillingSpec(contour=str(CAM / "cam_pocket.nc"), controller="hierarchical", q=1e-3, q_b=5.0,
                        model=ident["model"], record=str(rec)))
    assert m["faults"] == [] and m["depth_mm"] == 0.5 and m["spindle_rpm"] == 7000.0, m
    assert m["travel_samples"] > 2000 and m["max_force_N"] < 40.0, m
    assert m["steady_rms"]["force_error_N"] < 1.5 and m["max_transient_um"]["contour"] < 30.0, m
    r = load(str(rec))
    outs, names = r["output_names"], r["signal_names"]
    z = r["applied"][:, outs.index("u_z")] * 0.8191                     # the rig's mm per V
    rpm = r["applied"][:, outs.index("u_spindle")] * 1023.0
    lat = np.hypot(r["signals"][:, names.index("forces_x_N")], r["signals"][:, names.index("forces_y_N")])
    assert abs(z.max() - 5.0) < 1e-3 and abs(z.min() + 0.5) < 1e-3      # lifted to Z5, down to Z-0.5
    assert np.all(lat[z > 0.05] < 1.0)                                  # out of the stock: no chip (noise only)
    assert lat[z < -0.4].max() > 25.0                                   # in it: the force model's 30 N cut
    assert set(np.round(rpm)) == {0.0, 7000.0} and round(rpm[-1]) == 0.0   # M3 S7000, then M5
    # the travel is on the reference (the axes move) but not in the figures: measured against the cut
    # contour, the travel samples would be ~1 mm off
    from controllers.gcode import load_path
    from controllers.trajectories import interpolate, with_cut_feed
    path = with_cut_feed(load_path(str(CAM / "cam_pocket.nc"), 4.0, 3.0), m["reference_feed_mm_s"])
    ref = interpolate(path)
    travel = ~ref.cutting
    pts = np.column_stack([ref.x[travel], ref.y[travel]])
    assert path.distance(pts).max() > 0.5
    # the record's picture: the spindle (krpm) and Z (mm) on a panel of their own, in their units
    from hiltools.records import plot
    png = plot(str(rec), Path(__file__).resolve().parents[2] / "out" / "test-artifacts" / "cam_pocket_milling.png")
    assert png.stat().st_size > 50_000


def test_a_program_with_travel_is_refused_on_a_rig_without_spindle_and_z(ident, tmp_path):
    """Without the CNC_SPINDLE outputs the tool cannot leave the stock: travel would be cut."""
    text = (Path(__file__).parents[2] / "gateway" / "rigs" / "cnc-milling-virtual.toml").read_text()
    a, b = text.index("[drivers.u_spindle]"), text.index("# ---- the gateway")
    text = (text[:a] + text[b:]).replace('"u_spindle", "u_z"]', "]").replace(', ]', "]")
    rig = tmp_path / "no-toolhead.toml"
    rig.write_text(text.replace('name = "cnc-milling-virtual"', 'name = "no-toolhead"'))
    with pytest.raises(ValueError, match="line 24.*no spindle and Z outputs"):
        run(MillingSpec(contour=str(CAM / "cam_pocket.nc"), model=ident["model"], rig=str(rig)))


def test_a_program_beyond_the_z_stage_is_refused_before_anything_starts(ident, tmp_path):
    high = tmp_path / "high.nc"
    high.write_text((CAM / "cam_pocket.nc").read_text().replace("G0 Z5.", "G0 Z10."))
    with pytest.raises(ValueError, match=r"Z reaches 10 mm; u_z spans \[-8.191, 8.191\] mm"):
        run(MillingSpec(contour=str(high), model=ident["model"]))


def test_the_smooth_law_keeps_the_decentralized_corner_below_the_limit_with_a_smooth_command(ident, results):
    """Issue 29: with the volt step as the LQR's input (the sampling zero kept, an observer on the
    counts: ``voltage_law = "smooth"``), the decentralized case XIV at four of the suite's corner
    phases: no run trips, the right-corner force error of every phase is below the smallest of the
    paper's law's phases (36-67 N there, 2 of 8 tripping), and the command steps by millivolts, not
    volts. Its reversing-step share (~24 % of steps of ~1 mV) is reported, not bounded."""
    base = case_spec("XIV", ident["model"], voltage_law="smooth")
    sizes, _ = corner_phase_sizes(base, SUITE.PHASES)
    paper = [r["figures"]["right.force_error_N"] for r in results["XIV"]["phase_runs"] if not r["faults"]]
    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(lambda s: run(case_spec("XIV", ident["model"], voltage_law="smooth", size_mm=s)), sizes[::2]))
    for m in runs:
        assert m["faults"] == [] and m["voltage_law"] == "smooth", m["faults"]
        assert m["corners"]["right"]["force_error_N"] < min(paper), (m["corners"]["right"], paper)
        assert m["steady_rms"]["ex_um"] <= 0.215 and m["steady_rms"]["ey_um"] <= 0.215, m["steady_rms"]
        w = m["smoothness_steady_worst"]
        assert w["step_rms_V"] <= 0.01 and w["above_quarter_fs_rms_V"] <= 0.002, w


def test_the_smooth_law_on_the_hierarchical_case_holds_the_force_with_millivolt_steps(ident, results):
    """Case I (q/q_b = 2e-4) with the smooth law: the steady force error below the paper's law's
    median over the phases, the steady x error under a fifth of the paper's law's, and millivolt steps
    (the paper's law: ~11 V). Its residual of a few millivolts reverses ~64 % of its steps (docs/paper1.md)."""
    m = run(case_spec("I", ident["model"], voltage_law="smooth"))
    assert m["faults"] == []
    assert m["steady_rms"]["force_error_N"] < median(results, "I", "steady.force_error_N"), m["steady_rms"]
    assert m["steady_rms"]["ex_um"] < 0.2 * results["I"]["steady_rms"]["ex_um"], (m["steady_rms"], results["I"]["steady_rms"])
    assert m["smoothness_steady_worst"]["step_rms_V"] <= 0.02, m["smoothness_steady_worst"]
