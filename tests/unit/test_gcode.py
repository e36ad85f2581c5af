"""The G-code reader against programs as CAM software writes them (controllers/gcode.py)."""
from pathlib import Path

import numpy as np
import pytest

from controllers.gcode import read
from controllers.gcode import load_path
from controllers.trajectories import Arc, Dwell, Line, PathError, interpolate

CAM = Path(__file__).parent.parent / "data" / "cam_pocket.nc"


def test_a_cam_program_reads_whole():
    p = load_path(str(CAM))
    prog = p.program
    assert prog.ended_at == 31 and prog.ignored_after_end == 1          # N135 after M30: not read
    assert prog.tools == [(10, 1)] and prog.spindle_speeds() == {7000.0}
    assert (13, "G43 H1") in prog.modes and (14, "M8") in prog.modes and (17, "G64") in prog.modes
    assert sum(isinstance(q, Line) for q in p.parts) == 6          # 4 diamond edges, 2 rapids at Z5
    arcs = [q for q in p.parts if isinstance(q, Arc)]
    dwells = [q for q in p.parts if isinstance(q, Dwell)]
    assert len(arcs) == 1 and {d.why for d in dwells} == {"pause", "Z move", "dwell", "spindle"}
    assert any(d.why == "dwell" and d.duration_s == pytest.approx(0.2) for d in dwells)
    # the cut: the diamond (four lines) and the arc; the G0 moves at Z5 are travel
    cut = p.cut_parts()
    assert len(cut) == 5 and all(q.feed == pytest.approx(3.0) for q in cut)
    travel_moves = [q for i, q in enumerate(p.parts) if i in p.travel and not isinstance(q, Dwell)]
    assert len(travel_moves) == 2 and all(q.feed == pytest.approx(12.0) for q in travel_moves)
    # the metrics' contour is what is cut: the travel move to (1, 2) is not on it
    assert p.distance(np.array([[0.5, 1.0]]))[0] > 0.2


def test_travel_is_marked_on_the_reference():
    p = load_path(str(CAM))
    ref = interpolate(p)
    assert ref.cutting is not None and 0 < ref.cutting.sum() < len(ref)
    i = int(np.argmin(np.hypot(ref.x - 1.0, ref.y - 2.0)))            # the travel move's end
    assert not ref.cutting[i - 5]
    # the tool change, the plunges and the dwell hold the reference
    held = np.sum((np.diff(ref.x[:ref.moving_samples]) == 0) & (np.diff(ref.y[:ref.moving_samples]) == 0))
    assert held > 1000 + 200 + 2 * 25


def test_every_problem_is_listed_with_its_line_and_word():
    text = ("G21 G90\nG18\nG1 X1 F60\nG95\nG28 X0\nG41 D1\nG81 X1 Y1 Z-1 R1\nM98 P100\n"
            "G1 X2 A5\nG4\nM6\nG1 X1 (unclosed\nG1 X3 F9000\n")
    with pytest.raises(PathError) as e:
        read(text)
    msg = str(e.value)
    assert msg.startswith("12 problems in gcode:")           # line 6: G41 and its D word
    for ln, word in ((2, "G18"), (4, "G95"), (5, "G28"), (6, "G41"), (7, "G81"), (8, "M98"), (9, "A5"),
                     (10, "G4 needs"), (11, "M6 without a tool"), (12, "not closed"), (13, "F9000")):
        assert any(row.startswith(f"line {ln}:") and word in row for row in msg.splitlines()), (ln, word, msg)


def test_comments_with_semicolons_and_program_words():
    p = read("%\nO0042\n(a ; inside a comment)\nN5 G1 X1 F60 ; to the end (of the line\n/N6 X1 Y1 (block delete: run)\n%\n")
    assert len(p.parts) == 2 and p.parts[1].p1 == pytest.approx((1.0, 1.0))
    with pytest.raises(PathError, match="line 5: a '\\(' comment is not closed"):
        read("G1 X1 F60\n\n\n\nN6 X1 Y1 (open\n")


def test_work_offsets_and_the_surface():
    p = read("G55 G1 X1 Y0 F60\n", work_offsets_mm={"G55": [10.0, -2.0]})
    assert p.parts[0].p1 == pytest.approx((11.0, -2.0))
    with pytest.raises(PathError, match="work offset 'G60'"):
        read("G1 X1 F60\n", work_offsets_mm={"G60": [0, 0]})
    with pytest.raises(PathError, match="never cuts"):
        read("G0 Z5\nG1 X1 F60\n")
    # a cut below the surface with the spindle off is refused when the program runs a spindle
    with pytest.raises(PathError, match="spindle off"):
        read("S7000 M3\nG1 Z-1 F60\nM5\nG1 X2\n")
    q = read("G1 Z1 F60\nG1 X1\nG1 Z-0.5\nG1 X2\n", surface_z_mm=2.0)     # the surface at Z2: all cuts
    assert not q.travel


def test_each_part_knows_its_line():
    p = load_path(str(CAM))
    lines = p.program.part_lines
    assert len(lines) == len(p.parts)
    travel = sorted(p.travel)
    # N25 T1 M6: the tool change, with the tool where the program's first Z word (N40 Z5.) finds it
    assert lines[travel[0]] == 10
    assert lines[travel[1]] == 11                         # N30 S7000 M3: the wait for the spindle, lifted
    assert lines[travel[2]] == 15                         # N50 G0 Z1.: from Z5 down to Z1, above the part


def test_each_part_knows_its_z_and_a_program_its_tool_profile():
    from controllers.trajectories import interpolate, tool_profile
    p = load_path(str(CAM), 4.0, 3.0)
    assert p.z_mm[:5] == [(5.0, 5.0), (5.0, 5.0), (5.0, 1.0), (1.0, -0.5), (-0.5, -0.5)]   # M6, M3 at Z5, two Z moves, a cut
    ref = interpolate(p)
    z, rpm = tool_profile(p, ref, -0.25, 7000.0)
    plunge = ref.part == 3                                # G1 Z-0.5 from Z1: linear over its samples
    assert z[plunge][0] < 1.0 and z[plunge][-1] == -0.5 and np.all(np.diff(z[plunge]) < 0)
    assert z[0] == 5.0 and z[-1] == 5.0                   # the program starts and ends lifted
    spin = [i for i, q in enumerate(p.parts) if isinstance(q, Dwell) and q.why == "spindle"]
    assert len(spin) == 1 and p.parts[spin[0]].duration_s == 0.3    # the wait for spindle-at-speed after M3
    assert rpm[0] == 0.0 and rpm[ref.part == spin[0]][0] == 7000.0 and rpm[-1] == 0.0   # M3 S7000 ... M5
    # spindle words before one part (no wait between them): the last one wins, not the fastest
    last = read("G1 Z1 F60\nS7000 M3\nM5\nS6000 M3\nG1 Z-0.5\nG1 X1\n", spindle_wait_s=0.0)
    assert set(tool_profile(last, interpolate(last), -0.25, 6500.0)[1]) == {6000.0}
    # a 2-D contour (no Z words, no spindle words): in the cut at cut_z, at the default speed throughout
    q = read("G1 X1 F60\nG1 Y1\n")
    zq, rq = tool_profile(q, interpolate(q), -0.25, 6500.0)
    assert q.z_mm is None and set(zq) == {-0.25} and set(rq) == {6500.0}


def test_the_spindle_speed_word_before_its_m3_and_after_an_m5():
    p = read("S6500\nM3\nG1 Z-0.5 F60\nG1 X1\nM5\nG0 Z5\nM3\nG1 Z-0.5\nG1 X2\nS7000\nG1 X3\nM30\n")
    assert [rpm for _, _, rpm in p.program.spindle] == [6500.0, 0.0, 6500.0, 7000.0]
    with pytest.raises(PathError, match="line 1: M3 without a spindle speed"):
        read("M3\nG1 X1 F60\n")
