"""Reference paths and the constant-velocity interpolator (Paper I): diamond, freeform, G-code.

A :class:`Path` is a chain of primitives (lines, circular arcs, or one smooth closed curve), each
with its feed (mm/s). :func:`interpolate` walks it at the feed, one sample per period, and returns
the reference positions with the direction angle ``theta`` of the reference velocity and the
radius of curvature ``rho`` at every sample (``inf`` on lines), which the contour-error
aggregation needs (Paper I eq. 26-28). :meth:`Path.distance` is the true shortest distance from
points to the path, for metrics (not the controller's estimate).

Paths:

- **diamond** (Paper I): a rhombus with edges at +-20 deg from the x axis, starting at rest at the
  origin (its left corner), going up to the top corner, then the right, bottom and back: the left
  and right corners are 40 deg, top and bottom 140 deg. ``size_mm`` is the left-right diagonal.
- **freeform** (chosen here; the paper's figure is lost): the closed polar curve
  ``r(phi) = R (1 + 0.25 cos 3 phi)``, ``R = size_mm / 2``, shifted to start at the origin and
  travelled once counter-clockwise. Its curvature varies continuously, from a radius of
  curvature of 0.375 R at the three lobes' tips through six inflection points (straight for an
  instant) between them, and the axes reverse direction at different places along it (x three
  times, y twice a lap).
- **G-code** files: ``G00``, ``G01``, ``G02``, ``G03`` (with ``I``/``J`` or ``R``), ``F`` (mm/min),
  ``G90``/``G91``, ``G20``/``G21``; ``X``/``Y`` words; ``N`` line numbers and ``(...)``/``;``
  comments. Anything else is refused with its line number.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np

MAX_FEED_MM_S = 25.4


class PathError(ValueError):
    """A path that cannot be built (bad G-code, bad parameters)."""


@dataclass(frozen=True)
class Line:
    p0: tuple[float, float]
    p1: tuple[float, float]
    feed: float

    @property
    def length(self) -> float:
        return math.dist(self.p0, self.p1)

    def at(self, s: float):
        L = self.length
        f = s / L if L > 0 else 0.0
        th = math.atan2(self.p1[1] - self.p0[1], self.p1[0] - self.p0[0])
        return (self.p0[0] + f * (self.p1[0] - self.p0[0]), self.p0[1] + f * (self.p1[1] - self.p0[1]), th, math.inf)


@dataclass(frozen=True)
class Arc:
    center: tuple[float, float]
    radius: float
    a0: float            # start angle, rad
    sweep: float         # signed sweep, rad (> 0 counter-clockwise)
    feed: float

    @property
    def length(self) -> float:
        return abs(self.sweep) * self.radius

    def at(self, s: float):
        a = self.a0 + math.copysign(s / self.radius, self.sweep)
        x = self.center[0] + self.radius * math.cos(a)
        y = self.center[1] + self.radius * math.sin(a)
        th = a + math.copysign(math.pi / 2, self.sweep)
        return x, y, th, self.radius


@dataclass(frozen=True)
class PolarCurve:
    """Closed smooth curve ``r(phi) = R (1 + eps cos(n phi))``, shifted so phi = 0 is at ``origin``."""

    R: float
    eps: float
    n: int
    feed: float
    laps: float = 1.0
    _table: dict = field(default_factory=dict, compare=False, repr=False)

    def xy(self, phi):
        r = self.R * (1 + self.eps * np.cos(self.n * phi))
        return r * np.cos(phi) - self.R * (1 + self.eps), r * np.sin(phi)

    def d1(self, phi):
        r = self.R * (1 + self.eps * np.cos(self.n * phi))
        dr = -self.R * self.eps * self.n * np.sin(self.n * phi)
        return dr * np.cos(phi) - r * np.sin(phi), dr * np.sin(phi) + r * np.cos(phi)

    def d2(self, phi):
        r = self.R * (1 + self.eps * np.cos(self.n * phi))
        dr = -self.R * self.eps * self.n * np.sin(self.n * phi)
        ddr = -self.R * self.eps * self.n ** 2 * np.cos(self.n * phi)
        return (ddr * np.cos(phi) - 2 * dr * np.sin(phi) - r * np.cos(phi),
                ddr * np.sin(phi) + 2 * dr * np.cos(phi) - r * np.sin(phi))

    def _arc_table(self):
        if "phi" not in self._table:
            phi = np.linspace(0.0, 2 * math.pi * self.laps, int(40000 * self.laps) + 1)
            dx, dy = self.d1(phi)
            speed = np.hypot(dx, dy)
            s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(phi))])
            self._table.update(phi=phi, s=s)
        return self._table["phi"], self._table["s"]

    @property
    def length(self) -> float:
        return float(self._arc_table()[1][-1])

    def phi_of_s(self, s):
        phi, ss = self._arc_table()
        return np.interp(s, ss, phi)

    def at(self, s: float):
        ph = float(self.phi_of_s(s))
        x, y = self.xy(ph)
        dx, dy = self.d1(ph)
        ddx, ddy = self.d2(ph)
        cross = dx * ddy - dy * ddx
        rho = (dx * dx + dy * dy) ** 1.5 / abs(cross) if cross != 0 else math.inf   # Paper I eq. (28)
        return float(x), float(y), math.atan2(dy, dx), float(rho)


@dataclass
class Path:
    name: str
    parts: list
    kind: str = "segments"       # "segments" (lines/arcs) or "curve"
    corners: list = field(default_factory=list)   # (name, index of the part that starts there)

    @property
    def length(self) -> float:
        return sum(p.length for p in self.parts)

    def dense(self, step_mm: float = 0.002) -> np.ndarray:
        """Points along the path every ``step_mm`` (for distances and plots)."""
        pts = []
        for p in self.parts:
            n = max(2, int(math.ceil(p.length / step_mm)) + 1)
            for s in np.linspace(0.0, p.length, n):
                x, y, _, _ = p.at(float(s))
                pts.append((x, y))
        return np.array(pts)

    def distance(self, xy: np.ndarray, step_mm: float = 0.002) -> np.ndarray:
        """Shortest distance (mm) from each point of ``xy`` (N x 2) to the path.

        Lines and arcs exactly; a curve through its dense polyline with the nearest segment
        projected (error ~ step^2 / (8 rho): below 1e-6 mm here, 1 nm against a 107.5 nm count)."""
        xy = np.asarray(xy, float)
        if self.kind == "segments":
            d = np.full(len(xy), np.inf)
            for p in self.parts:
                d = np.minimum(d, _dist_primitive(p, xy))
            return d
        from scipy.spatial import cKDTree
        pts = self.dense(step_mm)
        _, idx = cKDTree(pts).query(xy)
        best = np.full(len(xy), np.inf)
        for off in (-1, 0):
            i0 = np.clip(idx + off, 0, len(pts) - 2)
            best = np.minimum(best, _dist_segments(pts[i0], pts[i0 + 1], xy))
        return best


def _dist_segments(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-30)
    t = np.clip(np.sum((p - a) * ab, axis=1) / L2, 0.0, 1.0)
    q = a + ab * t[:, None]
    return np.hypot(*(p - q).T)


def _dist_primitive(p, xy: np.ndarray) -> np.ndarray:
    if isinstance(p, Line):
        a = np.broadcast_to(np.array(p.p0), xy.shape)
        b = np.broadcast_to(np.array(p.p1), xy.shape)
        return _dist_segments(a, b, xy)
    c = np.array(p.center)
    v = xy - c
    ang = np.arctan2(v[:, 1], v[:, 0])
    rel = np.mod((ang - p.a0) * math.copysign(1.0, p.sweep), 2 * math.pi)
    on_arc = rel <= abs(p.sweep)
    d_arc = np.abs(np.hypot(v[:, 0], v[:, 1]) - p.radius)
    ends = []
    for s in (0.0, p.length):
        x, y, _, _ = p.at(s)
        ends.append(np.hypot(xy[:, 0] - x, xy[:, 1] - y))
    return np.where(on_arc, d_arc, np.minimum(*ends))


# ------------------------------------------------------------------------------ paths
def diamond(size_mm: float = 10.0, speed_mm_s: float = 8.0, half_angle_deg: float = 20.0) -> Path:
    if not 0 < size_mm <= 500:
        raise PathError(f"diamond size {size_mm} mm must be in (0, 500]")
    _check_feed(speed_mm_s)
    a = math.radians(half_angle_deg)
    h = size_mm / 2
    top = (h, h * math.tan(a))
    right = (size_mm, 0.0)
    bottom = (h, -h * math.tan(a))
    o = (0.0, 0.0)
    parts = [Line(o, top, speed_mm_s), Line(top, right, speed_mm_s), Line(right, bottom, speed_mm_s),
             Line(bottom, o, speed_mm_s)]
    return Path("diamond", parts, "segments", [("top", 1), ("right", 2), ("bottom", 3), ("left", 4)])


def freeform(size_mm: float = 10.0, speed_mm_s: float = 8.0, eps: float = 0.25, lobes: int = 3) -> Path:
    if not 0 < size_mm <= 500:
        raise PathError(f"freeform size {size_mm} mm must be in (0, 500]")
    _check_feed(speed_mm_s)
    return Path("freeform", [PolarCurve(size_mm / 2, eps, lobes, speed_mm_s)], "curve")


_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+))")


def gcode(text: str, name: str = "gcode", default_feed_mm_s: float = 8.0, rapid_mm_s: float = 20.0) -> Path:
    """Parse the 2-axis subset (see the module docstring); refuse anything else with its line."""
    _check_feed(default_feed_mm_s)
    _check_feed(rapid_mm_s)
    pos = (0.0, 0.0)
    absolute, scale, feed, mode = True, 1.0, default_feed_mm_s, None
    parts: list = []
    for ln, raw in enumerate(text.splitlines(), 1):
        line = re.sub(r"\(.*?\)", "", raw.split(";")[0]).strip()
        if not line or line.startswith("%"):
            continue
        rest = _WORD.sub("", line).strip()
        if rest:
            raise PathError(f"line {ln}: cannot read {rest!r} in {raw.strip()!r}")
        words = [(w.upper(), float(v)) for w, v in _WORD.findall(line)]
        vals: dict[str, float] = {}
        for w, v in words:
            if w == "G":
                g = int(v) if v == int(v) else v
                if g in (0, 1, 2, 3):
                    mode = g
                elif g == 90:
                    absolute = True
                elif g == 91:
                    absolute = False
                elif g == 20:
                    scale = 25.4
                elif g == 21:
                    scale = 1.0
                else:
                    raise PathError(f"line {ln}: G{v:g} is not supported (supported: G00 G01 G02 G03 G20 G21 G90 G91)")
            elif w == "M":
                raise PathError(f"line {ln}: M{v:g} is not supported: this interpreter draws 2-axis contours only")
            elif w in ("X", "Y", "I", "J", "R", "F", "N"):
                if w in vals:
                    raise PathError(f"line {ln}: {w} given twice")
                vals[w] = v
            else:
                raise PathError(f"line {ln}: word {w}{v:g} is not supported (supported: G X Y I J R F N)")
        if "F" in vals:
            feed = vals["F"] * scale / 60.0
            if not 0 < feed <= MAX_FEED_MM_S:
                raise PathError(f"line {ln}: feed F{vals['F']:g} is {feed:.2f} mm/s; allowed (0, {MAX_FEED_MM_S}] mm/s")
        if "X" not in vals and "Y" not in vals:
            if any(k in vals for k in ("I", "J", "R")):
                raise PathError(f"line {ln}: an arc needs an end point (X/Y)")
            continue
        if mode is None:
            raise PathError(f"line {ln}: a move before any G00/G01/G02/G03")
        tx = vals.get("X", None)
        ty = vals.get("Y", None)
        if absolute:
            end = (tx * scale if tx is not None else pos[0], ty * scale if ty is not None else pos[1])
        else:
            end = (pos[0] + (tx or 0.0) * scale, pos[1] + (ty or 0.0) * scale)
        if math.dist(pos, end) < 1e-9 and mode in (0, 1):
            continue
        if mode in (0, 1):
            parts.append(Line(pos, end, rapid_mm_s if mode == 0 else feed))
        else:
            parts.append(_arc(ln, pos, end, vals, scale, mode == 3, feed))
        pos = end
    if not parts:
        raise PathError("the G-code has no moves")
    corners = [(f"move {i}", i) for i in range(1, len(parts))
               if abs(_turn(parts[i - 1], parts[i])) > math.radians(5)]
    return Path(name, parts, "segments", corners)


def _arc(ln, p0, p1, vals, scale, ccw, feed) -> Arc:
    if "R" in vals:
        r = abs(vals["R"] * scale)
        d = math.dist(p0, p1)
        if d > 2 * r + 1e-9 or d == 0:
            raise PathError(f"line {ln}: R{vals['R']:g} cannot join the two points ({d:.4f} mm apart)")
        m = ((p0[0] + p1[0]) / 2, (p0[1] + p1[1]) / 2)
        hgt = math.sqrt(max(0.0, r * r - (d / 2) ** 2))
        ux, uy = (p1[0] - p0[0]) / d, (p1[1] - p0[1]) / d
        left = (m[0] - uy * hgt, m[1] + ux * hgt)
        right = (m[0] + uy * hgt, m[1] - ux * hgt)
        small = vals["R"] > 0              # R > 0: the shorter arc
        c = (right if ccw else left) if small else (left if ccw else right)
    else:
        if "I" not in vals and "J" not in vals:
            raise PathError(f"line {ln}: G0{3 if ccw else 2} needs I/J (centre offset) or R")
        c = (p0[0] + vals.get("I", 0.0) * scale, p0[1] + vals.get("J", 0.0) * scale)
    r0, r1 = math.dist(c, p0), math.dist(c, p1)
    if abs(r0 - r1) > 1e-3 * max(r0, 1e-3) + 1e-6:
        raise PathError(f"line {ln}: the arc's end is not on its circle (radii {r0:.4f} and {r1:.4f} mm)")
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


def _check_feed(v: float) -> None:
    if not 0 < v <= MAX_FEED_MM_S:
        raise PathError(f"feed {v} mm/s is outside (0, {MAX_FEED_MM_S}] mm/s (the table's limit)")


def load_path(spec: str, size_mm: float = 10.0, speed_mm_s: float = 8.0) -> Path:
    """``diamond``, ``freeform`` or a G-code file."""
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
    return gcode(text, p.stem, speed_mm_s)


# ------------------------------------------------------------------------------ interpolator
@dataclass
class Reference:
    """Reference samples r(k) = (x[k], y[k]) at k T; theta, rho at each; the part index."""

    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    rho: np.ndarray
    part: np.ndarray
    T: float
    moving_samples: int           # samples while the path is travelled (then it holds the end)
    corner_k: dict                # corner name -> sample at which the new part starts

    def __len__(self) -> int:
        return len(self.x)


def interpolate(path: Path, T: float = 1e-3, settle_s: float = 0.3) -> Reference:
    """Constant-velocity interpolation at each part's feed; holds the end for ``settle_s``."""
    xs, ys, ths, rhos, parts = [], [], [], [], []
    corner_k = {}
    s_in = 0.0              # arc length already travelled into the current part
    starts = {i: name for name, i in path.corners}
    k = 0
    for i, p in enumerate(path.parts):
        if i in starts:
            corner_k[starts[i]] = k
        L = p.length
        step = p.feed * T
        while s_in <= L:
            x, y, th, rho = p.at(s_in)
            xs.append(x); ys.append(y); ths.append(th); rhos.append(rho); parts.append(i)
            s_in += step
            k += 1
        # carry the remaining travel into the next part, at that part's feed
        nxt = path.parts[i + 1] if i + 1 < len(path.parts) else None
        s_in = (s_in - L) * (nxt.feed / p.feed) if nxt is not None else 0.0
    if "left" in starts.values():
        corner_k.setdefault("left", k)
    moving = k
    last = path.parts[-1]
    xe, ye, the, rhoe = last.at(last.length)
    for _ in range(int(round(settle_s / T))):
        xs.append(xe); ys.append(ye); ths.append(the); rhos.append(rhoe); parts.append(len(path.parts) - 1)
    return Reference(np.array(xs), np.array(ys), np.array(ths), np.array(rhos), np.array(parts), T, moving, corner_k)
