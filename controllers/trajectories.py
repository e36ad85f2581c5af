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
- **G-code** files, as CAM software writes them (:mod:`controllers.gcode`, which also holds
  :func:`~controllers.gcode.load_path`: a path by name or file): moves, arcs, units,
  work offsets, dwells, tool changes, the spindle, and Z: moves with the tool above the part are
  *travel* (``Path.travel``), on the reference but not part of the contour that is measured.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MAX_FEED_MM_S = 25.4
#: G00's feed: ~64 % of the table-top CNC's top speed (K * 10 V = 18.8 mm/s), leaving the feedback
#: volts to follow; at 20 mm/s the reference outran the axes and a plunge after a rapid began 0.2 mm off.
RAPID_MM_S = 12.0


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
class Dwell:
    """The reference holds ``at`` for ``duration_s`` (G4, a tool change, a Z move): no length."""

    at_xy: tuple[float, float]
    duration_s: float
    why: str = "dwell"
    feed: float = 1.0          # unused: the interpolator holds for duration_s

    @property
    def length(self) -> float:
        return 0.0

    def at(self, s: float):
        return self.at_xy[0], self.at_xy[1], 0.0, math.inf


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
    travel: set = field(default_factory=set)      # indices of parts with the tool above the part
    program: object = None                        # what a G-code program said besides its moves
    z_mm: list | None = None                      # per part (Z at its start, at its end), mm; None: no Z words

    def cut_parts(self) -> list:
        """The parts that cut (not travel, not dwells): the contour the metrics measure against."""
        return [p for i, p in enumerate(self.parts) if i not in self.travel and not isinstance(p, Dwell)]

    @property
    def length(self) -> float:
        return sum(p.length for p in self.parts)

    def dense(self, step_mm: float = 0.002) -> np.ndarray:
        """Points along the path every ``step_mm`` (for distances and plots)."""
        pts = []
        for p in self.cut_parts():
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
            for p in self.cut_parts():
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


def with_cut_feed(path: Path, feed_mm_s: float) -> Path:
    """The path with every cutting move at ``feed_mm_s`` (travel and dwells as they were): what a
    supervisory level that sets the feed (Paper II's eq. 19-20) makes of a program's F words."""
    from dataclasses import replace as _replace
    _check_feed(feed_mm_s)
    parts = [p if (i in path.travel or isinstance(p, Dwell)) else _replace(p, feed=feed_mm_s)
             for i, p in enumerate(path.parts)]
    return Path(path.name, parts, path.kind, list(path.corners), set(path.travel), path.program, path.z_mm)


def _check_feed(v: float) -> None:
    if not 0 < v <= MAX_FEED_MM_S:
        raise PathError(f"feed {v} mm/s is outside (0, {MAX_FEED_MM_S}] mm/s (the table's limit)")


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
    cutting: np.ndarray | None = None   # per sample: the tool cuts (not travel); None: all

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
        if isinstance(p, Dwell):                 # the reference holds; the next part starts at rest
            x, y, _, _ = p.at(0.0)
            th = ths[-1] if ths else 0.0
            for _ in range(int(round(p.duration_s / T))):
                xs.append(x); ys.append(y); ths.append(th); rhos.append(math.inf); parts.append(i)
                k += 1
            s_in = 0.0
            continue
        L = p.length
        step = p.feed * T
        while s_in <= L:
            x, y, th, rho = p.at(s_in)
            xs.append(x); ys.append(y); ths.append(th); rhos.append(rho); parts.append(i)
            s_in += step
            k += 1
        # carry the remaining travel into the next part, at that part's feed
        nxt = path.parts[i + 1] if i + 1 < len(path.parts) else None
        s_in = (s_in - L) * (nxt.feed / p.feed) if nxt is not None and not isinstance(nxt, Dwell) else 0.0
    if "left" in starts.values():
        corner_k.setdefault("left", k)
    moving = k
    last = path.parts[-1]
    xe, ye, the, rhoe = last.at(last.length)
    for _ in range(int(round(settle_s / T))):
        xs.append(xe); ys.append(ye); ths.append(the); rhos.append(rhoe); parts.append(len(path.parts) - 1)
    part = np.array(parts)
    cutting = None
    if path.travel:
        cutting = ~np.isin(part, sorted(path.travel))
    return Reference(np.array(xs), np.array(ys), np.array(ths), np.array(rhos), part, T, moving, corner_k, cutting)


def tool_profile(path: Path, ref: Reference, cut_z_mm: float, default_rpm: float) -> tuple[np.ndarray, np.ndarray]:
    """Per reference sample, what a part program asks of the tool: its Z (mm, program coordinates;
    a Z move goes linearly over its part, the settle holds the last) and the spindle speed (rpm;
    ``M3 S`` from its part on, ``M5`` 0, the state after the last move during the settle). A
    path without Z words is at ``cut_z_mm`` throughout (in the cut, a 2-D contour; the reader gives
    a program's parts before its first Z word that word's Z); a path without spindle words runs at
    ``default_rpm``, a program with them starts with the spindle stopped."""
    n, part = len(ref), ref.part
    z = np.full(n, float(cut_z_mm))
    if path.z_mm is not None:
        cuts = np.r_[0, np.nonzero(np.diff(part))[0] + 1]
        for a, b in zip(cuts, np.r_[cuts[1:], n]):
            z0, z1 = path.z_mm[int(part[a])]
            if z1 is None:
                continue
            m = max(0, min(b, ref.moving_samples) - a)      # (the settle after the path's end holds z1)
            if m:
                z[a:a + m] = z0 + (z1 - z0) * (np.arange(1, m + 1) / m)
            z[a + m:b] = z1
    prog = path.program
    if prog is None or not prog.spindle:
        return z, np.full(n, float(default_rpm))
    part_rpm = np.zeros(len(path.parts) + 1)
    for _, i, rpm in prog.spindle:                          # in program order (their parts do not go back): a later word wins
        part_rpm[min(i, len(path.parts)):] = rpm
    rpm = part_rpm[part]
    rpm[ref.moving_samples:] = part_rpm[-1]
    return z, rpm
