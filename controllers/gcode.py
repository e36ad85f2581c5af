"""The G-code reader: part programs as CAM software writes them, read into a 2-axis :class:`Path`.

What it reads (the whole file is checked at once; every problem is listed with its line and word):

- comments ``( ... )`` with anything inside (a ``;`` too), ``;`` to the end of the line, ``%``
  lines, ``O`` program numbers, ``N`` line numbers, a leading ``/`` (block delete: executed);
- moves ``G00 G01 G02 G03`` (arcs by ``I J`` or ``R``), ``F`` in mm/min (or in/min under ``G20``),
  ``G90/G91``, ``G20/G21``, ``G17`` (the XY plane; ``G18/G19`` refused), ``G94`` (feed per
  minute; ``G95`` refused), ``G54``-``G59`` work offsets (zero unless given: a rig's
  ``[gcode] work_offsets_mm``), ``G61/G64`` (exact stop / blending: recorded; the interpolator
  always stops exactly on the path), ``G40`` and ``G49``, ``G80`` (cancels: nothing to cancel),
  ``G43 H`` (tool length: recorded; Z only decides whether the tool cuts);
- ``Z``: the tool going up and down. A move with the tool at or above ``surface_z_mm`` (CAM's
  Z0, the top of the stock) at both ends is *travel*: it is on the reference (the axes move), but
  excluded from the contour metrics and from the contour the metrics measure against. A Z move
  without X/Y holds the reference for its duration (|dz| at the feed, or at the rapid rate for
  G00). A program without any Z word cuts everywhere (a 2-D contour file);
- ``M3/M4`` with ``S`` (spindle on, rpm), ``M5`` (off): recorded per move (the milling rig sets
  its spindle from them); ``M30``/``M2`` end the program (anything after is ignored and said);
  after a spindle start or speed change the reference holds ``spindle_wait_s`` (a machine's wait for
  spindle-at-speed); ``T`` with ``M6``: a tool change, a pause of ``tool_change_s`` with the reference held; ``M0``/``M1``
  a pause of the same length; ``G4 P`` a dwell of P *seconds* (LinuxCNC's reading; Fanuc's P is
  milliseconds: ``G4 X`` seconds is accepted too); ``M7/M8/M9`` coolant: recorded.

Everything else (G28 homing, G41/G42 cutter compensation, canned cycles G81-G89, G95, other
planes, subprograms) is refused with what is supported: a contour the reader cannot follow is not
guessed at.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path as FsPath

from .trajectories import MAX_FEED_MM_S, RAPID_MM_S, Arc, Dwell, Line, Path, PathError, diamond, freeform

MAX_DWELL_S = 60.0
#: After a spindle start or speed change the reference holds this long (a dwell "spindle"), as a
#: machine controller waits for its spindle-at-speed signal before it feeds: a cut started on a
#: spindle still ramping up takes a thicker chip than the force model's. 0.3 s covers a 15 000 rpm
#: change at the milling rig's 50 000 rpm/s drive ramp.
SPINDLE_WAIT_S = 0.3
_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")
_OFFSETS = ("G54", "G55", "G56", "G57", "G58", "G59")
SUPPORTED = ("G00 G01 G02 G03 G04 G17 G20 G21 G40 G43 G49 G54-G59 G61 G64 G80 G90 G91 G94; "
             "M0 M1 M2 M3 M4 M5 M6 M7 M8 M9 M30; F S T H P X Y Z I J R N O")


@dataclass
class Program:
    """What the program said besides its moves."""

    spindle: list = field(default_factory=list)      # (line, part index, rpm; 0 = off)
    tools: list = field(default_factory=list)        # (line, tool number)
    modes: list = field(default_factory=list)        # (line, "G61"/"G64"/"G43 H1"/"M8"...)
    part_lines: list = field(default_factory=list)   # the line each part of the path came from
    ended_at: int | None = None                      # the line of M30/M2
    ignored_after_end: int = 0                       # lines with words after it

    def spindle_speeds(self) -> set[float]:
        return {rpm for _, _, rpm in self.spindle if rpm > 0}


class _Problems:
    def __init__(self):
        self.items: list[str] = []

    def add(self, ln: int, text: str) -> None:
        self.items.append(f"line {ln}: {text}")

    def raise_if_any(self, name: str) -> None:
        if not self.items:
            return
        if len(self.items) == 1:
            raise PathError(self.items[0])
        shown = self.items[:50]
        more = f"\n... and {len(self.items) - 50} more" if len(self.items) > 50 else ""
        raise PathError(f"{len(self.items)} problems in {name}:\n" + "\n".join(shown) + more)


def _strip_comments(raw: str) -> tuple[str, str | None]:
    """The line without its comments; an error text for an unclosed parenthesis."""
    out, depth, i = [], 0, 0
    while i < len(raw):
        ch = raw[i]
        if ch == "(":
            depth += 1
        elif ch == ")":
            if depth == 0:
                return "".join(out), "a ')' without its '('"
            depth -= 1
        elif ch == ";" and depth == 0:
            break
        elif depth == 0:
            out.append(ch)
        i += 1
    if depth:
        return "".join(out), "a '(' comment is not closed on its line"
    return "".join(out), None


def read(text: str, name: str = "gcode", default_feed_mm_s: float = 8.0, rapid_mm_s: float = RAPID_MM_S,
         work_offsets_mm: dict | None = None, surface_z_mm: float = 0.0, tool_change_s: float = 1.0,
         spindle_wait_s: float = SPINDLE_WAIT_S) -> Path:
    """Read a part program into a :class:`Path` (its :class:`Program` on ``path.program``).

    One function on purpose (the one over 60 lines the house allows, ``tests/unit/test_imports.py``):
    a block's words act on one modal state (position, Z, units, absolute/incremental, feed, motion
    mode, work offset, spindle, pending tool), read top to bottom as a CNC's interpreter does; split,
    that state would travel between the pieces as a dozen variables."""
    for v, what in ((default_feed_mm_s, "default feed"), (rapid_mm_s, "rapid feed")):
        if not 0 < v <= MAX_FEED_MM_S:
            raise PathError(f"{what} {v} mm/s is outside (0, {MAX_FEED_MM_S}] mm/s (the table's limit)")
    offsets = {k: (0.0, 0.0) for k in _OFFSETS}
    for k, v in (work_offsets_mm or {}).items():
        if k not in offsets:
            raise PathError(f"work offset {k!r}: allowed {', '.join(_OFFSETS)}")
        try:
            ox, oy = (float(c) for c in list(v)[:2])
        except (TypeError, ValueError):
            raise PathError(f"work offset {k}: {v!r} is not [x_mm, y_mm]") from None
        offsets[k] = (ox, oy)
    P = _Problems()
    prog = Program()
    pos = (0.0, 0.0)          # machine coordinates of the tool, mm
    z: float | None = None    # program Z (mm) once a Z word is seen
    absolute, scale, feed, mode = True, 1.0, default_feed_mm_s, None
    offset = offsets["G54"]
    spindle, pending_tool = 0.0, None
    s_word: float | None = None  # the last S seen (an S on its own line, before its M3, is common)
    any_spindle_word = False
    parts: list = []
    zs: list = []             # per part: the program Z (mm) at its start and end; None before any Z word
    travel: set[int] = set()

    def above(z_from, z_to) -> bool:
        """Whether a part from Z ``z_from`` to ``z_to`` stays at or above the surface (travel); a
        program without Z words cuts everywhere."""
        if z_to is None:
            return False
        return min(z_to, z_from if z_from is not None else z_to) >= surface_z_mm
    prev_ln = 0
    for ln, raw in enumerate(text.splitlines(), 1):
        prog.part_lines.extend([prev_ln] * (len(parts) - len(prog.part_lines)))
        prev_ln = ln
        line, err = _strip_comments(raw)
        if err:
            P.add(ln, err)
            continue
        line = line.strip()
        if line.startswith("/"):
            line = line[1:].strip()
        if not line or line.startswith("%"):
            continue
        if prog.ended_at is not None:
            prog.ignored_after_end += 1
            continue
        rest = _WORD.sub("", line).strip()
        if rest:
            P.add(ln, f"cannot read {rest!r} in {raw.strip()!r}")
            continue
        words = [(w.upper(), float(v)) for w, v in _WORD.findall(line)]
        vals: dict[str, float] = {}
        gs, ms = [], []
        bad = False
        for w, v in words:
            if w == "G":
                gs.append(v)
            elif w == "M":
                ms.append(v)
            elif w in ("X", "Y", "Z", "I", "J", "R", "F", "S", "T", "H", "P", "N", "O"):
                if w in vals:
                    P.add(ln, f"{w} given twice")
                    bad = True
                vals[w] = v
            else:
                P.add(ln, f"word {w}{v:g} is not supported (supported: {SUPPORTED})")
                bad = True
        dwell_s = None          # (a line with a bad word still has its G words checked: every problem listed)
        for g in gs:
            gi = int(g) if g == int(g) else None
            if gi in (0, 1, 2, 3):
                mode = gi
            elif gi == 4:
                t = vals.get("P", vals.get("X"))
                if t is None or not 0 <= t <= MAX_DWELL_S:
                    P.add(ln, f"G4 needs a dwell P (seconds) in [0, {MAX_DWELL_S:g}]; got {t}")
                    bad = True
                else:
                    dwell_s = t
            elif gi == 17 or gi == 40 or gi == 49 or gi == 80 or gi == 94:
                pass
            elif gi in (18, 19):
                P.add(ln, f"G{gi}: only the XY plane (G17) is supported: the rig has x and y axes")
                bad = True
            elif gi == 95:
                P.add(ln, "G95 (feed per revolution) is not supported: F is read as feed per minute (G94)")
                bad = True
            elif gi == 20:
                scale = 25.4
            elif gi == 21:
                scale = 1.0
            elif gi == 90:
                absolute = True
            elif gi == 91:
                absolute = False
            elif gi is not None and 54 <= gi <= 59:
                offset = offsets[f"G{gi}"]
            elif gi in (61, 64):
                prog.modes.append((ln, f"G{gi}"))
            elif gi == 43:
                prog.modes.append((ln, f"G43 H{vals.get('H', 0):g}"))
            else:
                P.add(ln, f"G{g:g} is not supported (supported: {SUPPORTED})")
                bad = True
        if bad:
            continue
        if dwell_s is not None and any(k in vals for k in ("X", "Y", "Z")):
            P.add(ln, "G4 with a move on the same line: put the dwell on its own line")
            continue
        # M words: spindle, end, tool change, coolant
        if "S" in vals:
            s_word = abs(vals["S"])
        pause_s = 0.0
        spin_wait = 0.0
        for m in ms:
            mi = int(m) if m == int(m) else None
            if mi in (3, 4):
                if s_word is None:
                    P.add(ln, f"M{mi} without a spindle speed S (on its line or before it)")
                    bad = True
                any_spindle_word = True
                if (s_word or 0.0) != spindle:
                    spin_wait = spindle_wait_s
                spindle = s_word or 0.0
                prog.spindle.append((ln, len(parts), spindle))
            elif mi == 5:
                any_spindle_word = True
                spindle = 0.0
                prog.spindle.append((ln, len(parts), 0.0))
            elif mi in (30, 2):
                prog.ended_at = ln
            elif mi == 6:
                t = vals.get("T", pending_tool)
                if t is None:
                    P.add(ln, "M6 without a tool (T)")
                    bad = True
                else:
                    prog.tools.append((ln, int(t)))
                    pause_s += tool_change_s
            elif mi in (0, 1):
                pause_s += tool_change_s
            elif mi in (7, 8, 9):
                prog.modes.append((ln, f"M{mi}"))
            else:
                P.add(ln, f"M{m:g} is not supported (supported: {SUPPORTED})")
                bad = True
        if bad:
            continue
        m_ints = {int(m) for m in ms if m == int(m)}
        if "T" in vals and 6 not in m_ints:
            pending_tool = vals["T"]
        if "S" in vals and not m_ints & {3, 4}:
            if spindle > 0:                              # a new speed while it turns
                if s_word != spindle:
                    spin_wait = spindle_wait_s
                spindle = s_word
                prog.spindle.append((ln, len(parts), spindle))
        if "F" in vals:
            f = vals["F"] * scale / 60.0
            if not 0 < f <= MAX_FEED_MM_S:
                P.add(ln, f"feed F{vals['F']:g} is {f:.2f} mm/s; allowed (0, {MAX_FEED_MM_S}] mm/s")
                continue
            feed = f
        for what, secs in (("dwell", dwell_s), ("pause", pause_s or None), ("spindle", spin_wait or None)):
            if secs:                                     # at the tool's position: every part ends at pos
                parts.append(Dwell(pos, secs, what))
                zs.append((z, z))
                if above(z, z):
                    travel.add(len(parts) - 1)
        has_xy = "X" in vals or "Y" in vals
        if not has_xy and "Z" not in vals:
            if any(k in vals for k in ("I", "J", "R")):
                P.add(ln, "an arc needs an end point (X/Y)")
            continue
        if mode is None:
            P.add(ln, "a move before any G00/G01/G02/G03")
            continue
        z0 = z
        if "Z" in vals:
            z = vals["Z"] * scale if absolute else (z or 0.0) + vals["Z"] * scale
        rate = rapid_mm_s if mode == 0 else feed
        if not has_xy:                                   # the tool goes up or down: the reference holds
            dz = abs(z - (z0 if z0 is not None else z))
            if dz > 0:
                parts.append(Dwell(pos, dz / rate, "Z move"))
                zs.append((z0 if z0 is not None else z, z))
                if above(z0, z):
                    travel.add(len(parts) - 1)
            continue
        tx, ty = vals.get("X"), vals.get("Y")
        if absolute:
            end = (tx * scale + offset[0] if tx is not None else pos[0], ty * scale + offset[1] if ty is not None else pos[1])
        else:
            end = (pos[0] + (tx or 0.0) * scale, pos[1] + (ty or 0.0) * scale)
        if mode in (0, 1):
            if math.dist(pos, end) < 1e-9:
                continue
            parts.append(Line(pos, end, rate))
        else:
            try:
                parts.append(_arc(pos, end, vals, scale, mode == 3, feed))
            except PathError as exc:
                P.add(ln, str(exc))
                pos = end
                continue
        zs.append((z0 if z0 is not None else z, z))
        if above(z0, z):
            travel.add(len(parts) - 1)
        elif mode != 0 and any_spindle_word and spindle <= 0:
            P.add(ln, "a cut below the surface with the spindle off (M5 or no M3)")
        pos = end
    prog.part_lines.extend([prev_ln] * (len(parts) - len(prog.part_lines)))
    P.raise_if_any(name)
    first = next((zz for zz in zs if zz[1] is not None), None)
    if first is not None:               # before the first Z word the tool is where that word finds it
        for j, zz in enumerate(zs):
            if zz[1] is not None:
                break
            zs[j] = (first[0], first[0])
            if above(first[0], first[0]):
                travel.add(j)
    if not any(not isinstance(p, Dwell) for p in parts):
        raise PathError("the G-code has no moves")
    if all(i in travel for i, p in enumerate(parts) if not isinstance(p, Dwell)):
        raise PathError("the G-code never cuts: every move is above the surface (Z >= "
                        f"{surface_z_mm:g} mm); is the surface at another Z?")
    moves = [i for i, p in enumerate(parts) if not isinstance(p, Dwell)]
    corners = []
    for a, b in zip(moves, moves[1:]):
        if a in travel or b in travel:
            continue
        if abs(_turn(parts[a], parts[b])) > math.radians(5):
            corners.append((f"move {b}", b))
    path = Path(name, parts, "segments", corners, travel=travel,
                z_mm=zs if any(z1 is not None for _, z1 in zs) else None)
    path.program = prog
    return path


def _arc(p0, p1, vals, scale, ccw, feed) -> Arc:
    if "R" in vals:
        r = abs(vals["R"] * scale)
        d = math.dist(p0, p1)
        if d > 2 * r + 1e-9 or d == 0:
            raise PathError(f"R{vals['R']:g} cannot join the two points ({d:.4f} mm apart)")
        m = ((p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2)
        hgt = math.sqrt(max(0.0, r * r - (d / 2) ** 2))
        ux, uy = (p1[0] - p0[0]) / d, (p1[1] - p0[1]) / d
        left = (m[0] - uy * hgt, m[1] + ux * hgt)
        right = (m[0] + uy * hgt, m[1] - ux * hgt)
        small = vals["R"] > 0              # R > 0: the shorter arc
        c = (right if ccw else left) if small else (left if ccw else right)
    else:
        if "I" not in vals and "J" not in vals:
            raise PathError(f"G0{3 if ccw else 2} needs I/J (centre offset) or R")
        c = (p0[0] + vals.get("I", 0.0) * scale, p0[1] + vals.get("J", 0.0) * scale)
    r0, r1 = math.dist(c, p0), math.dist(c, p1)
    if abs(r0 - r1) > 1e-3 * max(r0, 1e-3) + 1e-6:
        raise PathError(f"the arc's end is not on its circle (radii {r0:.4f} and {r1:.4f} mm)")
    a0 = math.atan2(p0[1] - c[1], p0[0] - c[0])
    a1 = math.atan2(p1[1] - c[1], p1[0] - c[0])
    sweep = (a1 - a0) % (2 * math.pi) if ccw else -((a0 - a1) % (2 * math.pi))
    if abs(sweep) < 1e-12:
        sweep = 2 * math.pi if ccw else -2 * math.pi       # a full circle
    return Arc(c, r0, a0, sweep, feed)


def _turn(a, b) -> float:
    ta = a.at(a.length)[2]
    tb = b.at(0.0)[2]
    return (tb - ta + math.pi) % (2 * math.pi) - math.pi


def gcode(text: str, name: str = "gcode", default_feed_mm_s: float = 8.0, rapid_mm_s: float = RAPID_MM_S, **kw) -> Path:
    """A G-code program as a path (:func:`read`)."""
    return read(text, name, default_feed_mm_s, rapid_mm_s, **kw)


def load_path(spec: str, size_mm: float = 10.0, speed_mm_s: float = 8.0, **gcode_kw) -> Path:
    """``diamond``, ``freeform`` or a G-code file (``gcode_kw``: :func:`controllers.gcode.read`'s
    work_offsets_mm, surface_z_mm, tool_change_s)."""
    if spec == "diamond":
        return diamond(size_mm, speed_mm_s)
    if spec == "freeform":
        return freeform(size_mm, speed_mm_s)
    p = FsPath(spec)
    if not p.is_file():
        raise PathError(f"contour {spec!r}: not 'diamond', 'freeform' or an existing G-code file")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise PathError(f"contour {spec!r} is not a text file (G-code is plain text)") from None
    return gcode(text, p.stem, speed_mm_s, **gcode_kw)
