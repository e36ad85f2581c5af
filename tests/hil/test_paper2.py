"""Paper II through the gateway: the force model identified on the virtual milling rig, then
hierarchical and decentralized runs of the diamond (lockstep, three processes each), and CAM
programs: one that stays in the cut, one with travel (the spindle and Z over CNC_SPINDLE).

What holds and what does not (README, "Paper II"): the axis errors rise with q/q_b, and at matched
emphasis the hierarchical controller's right-corner force error is below the decentralized one's;
the right-corner force error does *not* fall with q/q_b (2 N in case I, 15-19 N in VII-IX: the
force-weighted law chases the encoder's quantisation), and decentralized cases overshoot the
tool-breakage limit at the right corner, where the interlock stops them (pinned here as the
safety test it is).
Two runs beyond the suite: the force cap (not Paper II's) on the stiff corners, and the weights
read for axis errors in um with the cap, whose force trend is Paper II's (README, "Paper II").
The cases, figures and tolerances are the suite ``experiments.suites.Paper2`` (what ``hil regress``
runs); the figures are compared with ``experiments/golden/paper2.json`` (``HIL_UPDATE_GOLDEN=1 make
test`` rewrites it).
"""
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from experiments.milling import MillingSpec, run
from experiments.suites import Context, suite

pytestmark = pytest.mark.hil
SUITE = suite("paper2")
RIG = SUITE.default_rig


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    return SUITE.prepare(Context(RIG, workdir=str(tmp_path_factory.mktemp("millid"))))


@pytest.fixture(scope="module")
def ident(prepared):
    return prepared["identification"]


@pytest.fixture(scope="module")
def results(prepared, tmp_path_factory):
    rec = tmp_path_factory.mktemp("milling")
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {c: pool.submit(SUITE.run_case, c, Context(RIG, record=str(rec / f"case_{c}.h5"), prepared=prepared))
                   for c in SUITE.cases}
        return {c: f.result() for c, f in futures.items()}


def test_identified_model(ident):
    """Eq. (18) from the dynamometer's record of 36 open-loop cuts (Paper II: 0.26 % RMS)."""
    assert ident["rms_pct"] < 0.5 and ident["max_abs_error_pct"] < 1.5, ident
    assert len(ident["points"]) == 36
    assert all(p["force_std_N"] < 0.02 * p["force_N"] + 0.05 for p in ident["points"])   # steady, open-loop cuts
    assert 2.9 < ident["feed_for_30N_at_7000rpm_0.5mm_mm_s"] < 3.1


def test_axis_errors_rise_with_force_emphasis(results):
    I, IX = results["I"]["corners"]["right"], results["IX"]["corners"]["right"]
    assert IX["ex"] > 3 * I["ex"] and IX["ey"] > I["ey"]
    for c in ("I", "VII", "IX"):
        assert results[c]["faults"] == [], c
        assert results[c]["steady_rms"]["force_error_N"] < 1.5, (c, results[c]["steady_rms"])


def test_hierarchical_force_error_below_decentralized_at_matched_emphasis(results):
    """Paper II Fig. 8: q/q_b of the hierarchical against 1/q_b of the decentralized (VII-XIV at 1, IX-XVI at 5)."""
    for h, d in (("VII", "XIV"), ("IX", "XVI")):
        fh = results[h]["corners"]["right"]["force_error_N"]
        fd = results[d]["corners"]["right"]["force_error_N"]
        assert fh < 0.5 * fd, (h, fh, d, fd)


def test_tool_breakage_interlock_is_consistent_with_the_force(results):
    """The decentralized law's right corner is violent: the x reversal saturates, the axis lags,
    then overspeeds to catch up, and the lateral force reaches 75-115 N (which of the cases passes
    100 N moves with the fourth digit of the identified model: README). Whatever the
    run, a force past the limit latches the tool-breakage interlock and stops the axes, and a
    latched interlock saw the force past it."""
    tripped = [c for c, m in results.items() if "force_limit" in m["faults"]]
    assert tripped, {c: m["max_force_N"] for c, m in results.items()}
    for c, m in results.items():
        assert set(m["faults"]) <= {"force_limit"}, (c, m["faults"])
        if c in tripped:
            assert 100.0 <= m["max_force_N"] < 140.0, (c, m["max_force_N"])
        else:
            assert m["max_force_N"] < 100.0, (c, m["max_force_N"])
    assert not {"I", "VII", "IX"} & set(tripped)
    assert all(results[c]["max_force_N"] < 40.0 for c in ("I", "VII", "IX"))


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
    70 N (README "Paper II": the reading whose force trend is Paper II's, the cap that keeps its
    near-deadbeat corners off the breakage limit): over Table 1 the right-corner force error falls
    as q/q_b rises and the axes settle slower; at matched emphasis the hierarchical force error is
    below the decentralized one's; no run trips."""
    from experiments.milling import case_spec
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
    """Lockstep runs are deterministic: the figures are the golden file's within 10 % (or 0.5);
    the steady figures of a run the interlock stopped are not a controller's and are skipped."""
    from .helpers import check_golden
    check_golden(SUITE, results)


def test_report_from_the_runs(results, tmp_path):
    from experiments.milling import write_report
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

    from gateway.records import load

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
    from controllers.trajectories import interpolate, load_path, with_cut_feed
    path = with_cut_feed(load_path(str(CAM / "cam_pocket.nc"), 4.0, 3.0), m["reference_feed_mm_s"])
    ref = interpolate(path)
    travel = ~ref.cutting
    pts = np.column_stack([ref.x[travel], ref.y[travel]])
    assert path.distance(pts).max() > 0.5
    # the record's picture: the spindle (krpm) and Z (mm) on a panel of their own, in their units
    from gateway.records import plot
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
