"""Paper I: hierarchical optimal contour control, and its decentralized special case (q = 0).

Per sample (eq. 25), with the error state ``x_b = [e_x(k-2), e_x(k-1), e_x(k), e_y(k-2), e_y(k-1), e_y(k)]``
and ``e = r - x``:

    b1 u(k) = r(k+1) + a1 r(k) + a2 r(k-1) + a3 r(k-2) + [K_b x_b(k)]_axis - b2 u(k-1) - b3 u(k-2)

for each axis, with ``K_b`` the steady-state optimal gain for the contour aggregation
``C = [0 0 c_x 0 0 c_y]``: on a line ``c_x = l_y / L``, ``c_y = -l_x / L`` (eq. 26), constant per
segment, so its exact gain is solved once, off line, per segment; on an arc or a curve
``c_x = sin(theta) + e_x / (2 rho)``, ``c_y = -(cos(theta) + e_y / (2 rho))`` (eq. 27-28) change every
sample, and the gain comes from the cached table (:mod:`controllers.gains`). The voltage is
saturated at +-10 V and the *saturated* value goes into the controller's own ``u`` history
(otherwise the integral action of the IMP winds up); where the gateway reports what the DACs
actually held (the sample's ``applied``: a late command is not applied, the previous one holds;
the safety supervisor may have put an output safe), that replaces the controller's own value.

A position the gateway marks as old (``sample.age``: its answer was late or lost) is carried
forward to ``x(k)`` by the axis model (:class:`controllers.errorspace.PositionPredictor`) rather
than taken as ``x(k)``, which would look like a sample of travel and be answered with a kick.

The reference starts at the first sample the controller is given (the tool at rest at the start
of the path) and holds the path's end after it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hillink.protocol import RigInfo, Sample
from hilconf import setting

from .base import Controller, ControllerError
from .errorspace import (VOLTAGE_LAWS, AxisModel, PositionPredictor, SmoothLaw, Weights, bottom_level, coulomb_steps,
                         exact_gain, observer_gain, smooth_axis, smooth_gain, zpetc_steps)
from .gains import GainTable
from .registry import controller
from .gcode import load_path
from .trajectories import Dwell, Line, interpolate

#: How the contour error is aggregated past a sharp corner between two lines: ``eq26`` as Paper I
#: (the distance to the line of the edge the reference is on), ``apex`` the distance to the corner
#: itself while the tool is past it (:meth:`HierarchicalContour.aggregation`).
CORNER_LAWS = ("eq26", "apex")
#: A joint between two lines turning more than this is a corner for the apex law, rad.
APEX_MIN_TURN = math.radians(5.0)

PAPER1 = {"tau_x_s": 9.943e-3, "tau_y_s": 1.044e-2, "K_x": 1.882, "K_y": 1.764}


@dataclass(frozen=True)
class GcodeSettings:
    """How a path follower reads a G-code file (:func:`controllers.gcode.read`): shared by the
    contour and the milling controllers."""

    work_offsets_mm: dict = setting({}, unit="mm", doc="G-code work offsets, G54-G59 -> [x, y] (default all zero)")
    surface_z_mm: float = setting(0.0, unit="mm", minval=-1000.0, maxval=1000.0,
                                  doc="G-code: Z of the part's top; moves at or above it are travel")
    tool_change_s: float = setting(1.0, unit="s", minval=0.0, maxval=600.0, doc="G-code: the pause of an M6 or M0/M1")
    spindle_wait_s: float = setting(0.3, unit="s", minval=0.0, maxval=60.0,
                                    doc="G-code: the hold after a spindle start or speed change (spindle-at-speed)")


@dataclass(frozen=True)
class VoltageLawSettings(GcodeSettings):
    """The voltage law of an error-space path follower (Paper I's contour and Paper II's milling
    controllers), :class:`controllers.errorspace.SmoothLaw`'s constants and its friction feed-forward."""

    voltage_law: str = setting("paper", choices=VOLTAGE_LAWS,
                               doc="paper: eq. (25)/(36) as printed (cancels the sampling zero: chatters); smooth: the zero kept, "
                                   "an observer on the counts, ZPETC feed-forward (docs/paper1.md)")
    smoothing: float = setting(8.0, above=0.0, maxval=1e6,
                               doc="smooth law: the weight of a volt step in units of the paper's r_b on (b1'+b2') du "
                                   "(1: the paper's cost at low frequency)")
    observer_process_ratio: float = setting(1e-6, above=0.0, maxval=1e6,
                                            doc="smooth law: the error model's noise against the counts' quantisation noise")
    coulomb_x_mm_s: float = setting(0.0, unit="mm/s", minval=0.0, maxval=100.0,
                                    doc="smooth law: x's Coulomb friction, fed forward where the reference reverses "
                                        "(hil identify cnc's coulomb_mm_s; 0: none)")
    coulomb_y_mm_s: float = setting(0.0, unit="mm/s", minval=0.0, maxval=100.0,
                                    doc="smooth law: y's Coulomb friction, fed forward where the reference reverses")


@dataclass(frozen=True)
class ContourSettings(VoltageLawSettings):
    """contour: ``diamond``, ``freeform`` or a G-code file; size_mm, speed_mm_s (the
    interpolator's feed); q, q_b, r_b: the weights (Paper I: R_b = 8 I2, Q_b = q_b I6); the axis
    models (default Paper I's); grid: gain-table nodes per side; settle_s: time held at the end;
    predict_stale: carry a late or lost position forward with the axis model (default true; false
    takes the last value received as x(k), to compare)."""

    contour: str = setting("diamond", doc="diamond, freeform, or a G-code file")
    size_mm: float = setting(10.0, unit="mm", above=0.0, maxval=1000.0, doc="the built-in contour's size")
    speed_mm_s: float = setting(8.0, unit="mm/s", above=0.0, maxval=1000.0, doc="the interpolator's feed")
    settle_s: float = setting(0.3, unit="s", minval=0.0, maxval=600.0, doc="time held at the path's end")
    q: float = setting(1e-3, minval=0.0, maxval=1e6, doc="weight of the contour error (0: decentralized)")
    q_b: float = setting(0.1, above=0.0, maxval=1e6, doc="weight of the axis errors, Q_b = q_b I6")
    r_b: float = setting(8.0, above=0.0, maxval=1e6, doc="weight of the inputs, R_b = r_b I2")
    tau_x_s: float = setting(PAPER1["tau_x_s"], unit="s", above=0.0, maxval=10.0, doc="x axis time constant")
    tau_y_s: float = setting(PAPER1["tau_y_s"], unit="s", above=0.0, maxval=10.0, doc="y axis time constant")
    K_x: float = setting(PAPER1["K_x"], unit="mm/s/V", above=0.0, maxval=1e4, doc="x axis gain")
    K_y: float = setting(PAPER1["K_y"], unit="mm/s/V", above=0.0, maxval=1e4, doc="y axis gain")
    T: float = setting(1e-3, unit="s", above=0.0, maxval=1.0, doc="sample period (must be the rig's)")
    grid: int = setting(61, unit="nodes", minval=5, maxval=401, doc="gain-table nodes per side")
    limit_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="output saturation")
    predict_stale: bool = setting(True, doc="carry a late or lost position forward with the axis model")
    corner_law: str = setting("eq26", choices=CORNER_LAWS,
                              doc="eq26: Paper I's aggregation everywhere; apex: past a sharp corner, the distance to its apex (docs/paper1.md)")


def gcode_options(s) -> dict:
    """The G-code reader's options from a controller's settings (:func:`controllers.gcode.read`)."""
    return {"work_offsets_mm": dict(s.work_offsets_mm), "surface_z_mm": s.surface_z_mm, "tool_change_s": s.tool_change_s,
            "spindle_wait_s": s.spindle_wait_s}


class PathFollower(Controller):
    """A controller that follows a reference path on the two CNC axes (settings: contour,
    size_mm, speed_mm_s, settle_s, T): builds the reference and checks the rig at reset."""

    #: the rig outputs beyond u_x, u_y this controller commands (the milling controllers: the spindle and Z)
    toolhead_outputs: tuple[str, ...] = ()

    def __init__(self, settings=None):
        super().__init__(settings)
        s = self.settings
        self.path = load_path(s.contour, s.size_mm, s.speed_mm_s, **gcode_options(s))
        self.ref = interpolate(self.path, s.T, s.settle_s)

    @property
    def samples(self) -> int:
        return len(self.ref)

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        if abs(rig.sample_period_s - self.settings.T) > 1e-12:
            raise ControllerError(f"the rig samples every {rig.sample_period_s} s; the controller was built for T = {self.settings.T} s")
        for n in ("x_mm", "y_mm"):
            if n not in rig.signal_names:
                raise ControllerError(f"rig {rig.name} has no input {n}")
        if rig.output_names[:2] != ("u_x", "u_y"):
            raise ControllerError(f"rig {rig.name} outputs are {rig.output_names}, expected u_x, u_y")
        other = [o for o in rig.output_names[2:] if o not in self.toolhead_outputs]
        if other:
            raise ControllerError(f"rig {rig.name} has the outputs {', '.join(other)} besides u_x, u_y, which the "
                                  f"{self.name} controller does not command"
                                  + ("; the milling controllers command a spindle and Z (milling, milling-decentralized)"
                                     if set(other) & {"u_spindle", "u_z"} else ""))
        self.k0 = None
        self.saturated = 0

    def resume(self, sample) -> None:
        """Histories and integrators start again; the reference keeps its time (the path went on)."""
        k0, sat = self.k0, self.saturated
        self.reset(self.rig)
        self.k0, self.saturated = k0, sat


#: the settings a gain table depends on (its artifact key), as ``hil build gains`` takes them
TABLE_SETTINGS = ("q", "q_b", "r_b", "tau_x_s", "tau_y_s", "K_x", "K_y", "T", "grid", "voltage_law", "smoothing")


def table_inputs(s: ContourSettings) -> tuple[AxisModel, AxisModel, Weights, int]:
    return AxisModel(s.tau_x_s, s.K_x, s.T), AxisModel(s.tau_y_s, s.K_y, s.T), Weights(s.q, s.q_b, s.r_b), s.grid


def smooth_law(s) -> SmoothLaw | None:
    """The smooth law's design constants from a controller's settings; None for the paper's law."""
    if getattr(s, "voltage_law", "paper") != "smooth":
        return None
    return SmoothLaw(s.smoothing, s.observer_process_ratio)


def needs_table(s: ContourSettings, q_zero: bool = False) -> bool:
    """Whether a controller with these settings reads the gain table: q > 0 and a path with arcs or curves."""
    return not q_zero and s.q > 0 and any(not isinstance(p, (Line, Dwell))
                                          for p in load_path(s.contour, s.size_mm, s.speed_mm_s, **gcode_options(s)).parts)


def build_command(s: ContourSettings) -> str:
    """``hil build gains --set ...`` for the table these settings need (non-default inputs only)."""
    d = ContourSettings()
    sets = " ".join(f"--set {k}={getattr(s, k)!r}" for k in TABLE_SETTINGS if getattr(s, k) != getattr(d, k))
    return f"hil build gains {sets}".rstrip()


@controller
class HierarchicalContour(PathFollower):
    """Paper I: hierarchical optimal contour control (contour and axis errors weighed by q, q_b)"""

    name = "hierarchical"
    Settings = ContourSettings
    force_q_zero = False

    def __init__(self, settings=None):
        super().__init__(settings)
        s = self.settings
        self._check_weights()
        self.q = 0.0 if self.force_q_zero else s.q
        self.mx = AxisModel(s.tau_x_s, s.K_x, s.T)
        self.my = AxisModel(s.tau_y_s, s.K_y, s.T)
        self.w = Weights(self.q, s.q_b, s.r_b)
        self.law = smooth_law(s)
        A, B = bottom_level(self.mx, self.my)
        # off line: one exact gain per straight part; the table for arcs and curves
        self.part_gain: dict[int, np.ndarray] = {}
        needs_table = False
        th = 0.0
        for i, p in enumerate(self.path.parts):
            if isinstance(p, Line):
                th = math.atan2(p.p1[1] - p.p0[1], p.p1[0] - p.p0[0])
                self.part_gain[i] = self._exact(A, B, math.sin(th), -math.cos(th))
            elif isinstance(p, Dwell):         # the reference holds; its direction is the last move's
                self.part_gain[i] = self._exact(A, B, math.sin(th), -math.cos(th))
            else:
                needs_table = True
                th = p.at(p.length)[2]
        # the apex law: for each line that starts at a sharp corner, the apex and both edges' directions
        self._apex: dict[int, tuple] = {}
        self._end: tuple | None = None
        self._apex_on = False
        self.apex_samples = 0
        if s.corner_law == "apex" and self.q > 0:
            self._find_apexes(self.path.parts)
            needs_table = needs_table or bool(self._apex)
        self.table = None
        if needs_table and self.q > 0:
            self.table = GainTable.load(self.mx, self.my, self.w, s.grid, law=self.law)
            if self.table is None:
                raise ControllerError(f"no gain table for these settings in {GainTable.path_for(self.mx, self.my, self.w, s.grid, law=self.law).parent} "
                                      f"(the path has arcs or curves); build it first: {build_command(s)}")
        if needs_table and self.q == 0:
            K0 = self._exact(A, B, 0.0, 0.0)          # q = 0: the gain does not depend on C
            for i in range(len(self.path.parts)):
                self.part_gain.setdefault(i, K0)
        self.ax, self.bx = self.mx.a, self.mx.b
        self.ay, self.by = self.my.a, self.my.b
        self._lists()
        self._smooth_setup()

    def _exact(self, A: np.ndarray, B: np.ndarray, cx: float, cy: float) -> np.ndarray:
        """The exact gain of this controller's law at ``(cx, cy)``: K_b (2x6) or the smooth law's K (2x8)."""
        if self.law is None:
            return exact_gain(A, B, self.w, cx, cy)
        return smooth_gain(self.mx, self.my, self.w, self.law, cx, cy)

    def _smooth_setup(self) -> None:
        """Off line, for the smooth law: each axis's observer gain and (A, B) rows as floats, and
        the ZPETC feed-forward steps and residuals of the whole reference as lists."""
        if self.law is None:
            return
        res = 1.075e-4        # mm per count; the observer's gain depends on observer_process_ratio only
        s = self.settings
        self._obs, self._fric = [], []
        for m, r, fc in ((self.mx, self.ref.x, s.coulomb_x_mm_s), (self.my, self.ref.y, s.coulomb_y_mm_s)):
            A, B = smooth_axis(m)
            du, left = zpetc_steps(r, m)
            self._obs.append((tuple(observer_gain(m, self.law, res).tolist()), tuple(A[2].tolist()), float(B[2, 0]),
                              du.tolist(), left.tolist()))
            self._fric.append(coulomb_steps(r, fc / m.K, m.T).tolist())

    def _check_weights(self) -> None:
        """The weights q, q_b, r_b finite and >= 0, q_b and r_b > 0 (ControllerError otherwise)."""
        s = self.settings
        for key in ("q", "q_b", "r_b"):
            v = getattr(s, key)
            if not (math.isfinite(v) and v >= 0) or (key == "r_b" and v <= 0):
                raise ControllerError(f"{key} = {v} must be a finite number >= 0 (r_b > 0)")
        if s.q_b <= 0:
            raise ControllerError("q_b must be > 0 (Q_b = q_b I6 must be positive definite for the DARE)")

    def _find_apexes(self, parts: list) -> None:
        """The apex law's corners: ``_apex`` (each line starting at a turn over APEX_MIN_TURN rad) and ``_end``."""
        for i in range(1, len(parts)):
            a, b = parts[i - 1], parts[i]
            if isinstance(a, Line) and isinstance(b, Line) and a.length > 0 and b.length > 0:
                t1 = ((a.p1[0] - a.p0[0]) / a.length, (a.p1[1] - a.p0[1]) / a.length)
                t2 = ((b.p1[0] - b.p0[0]) / b.length, (b.p1[1] - b.p0[1]) / b.length)
                turn = math.atan2(t1[0] * t2[1] - t1[1] * t2[0], t1[0] * t2[0] + t1[1] * t2[1])
                if abs(turn) > APEX_MIN_TURN:
                    self._apex[i] = (b.p0[0], b.p0[1], t1[0], t1[1], t2[0], t2[1])
        last = parts[-1]
        if self._apex and isinstance(last, Line) and last.length > 0:
            # the path's end is an apex too: past it, the nearest point of the path is the end point
            t = ((last.p1[0] - last.p0[0]) / last.length, (last.p1[1] - last.p0[1]) / last.length)
            self._end = (len(parts) - 1, last.p1[0], last.p1[1], t[0], t[1])

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        self.ex = [0.0, 0.0, 0.0]      # e(k-2), e(k-1), e(k)
        self.ey = [0.0, 0.0, 0.0]
        self.ux = [0.0, 0.0]           # u(k-1), u(k-2) as applied (saturated)
        self.uy = [0.0, 0.0]
        self.last_c = (0.0, 0.0)
        # a position whose answer was late or lost (sample.age > 0) is carried forward by the model
        self.px, self.py = PositionPredictor(self.mx), PositionPredictor(self.my)
        # the smooth law's observed state per axis, [e(k-2), e(k-1), e(k), du_fb(k-1)], and what it commanded
        self.zx, self.zy = [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]
        self.asked = [0.0, 0.0]

    def resume(self, sample) -> None:
        """After a reset the law's histories start from the state now, not from zeros: the errors
        as they are (three equal samples: no error step, which its gain answered as one), the
        volts as applied (the DACs' held or ramping output), the position predictors at the axes'
        positions; the reference keeps its time (the path went on)."""
        super().resume(sample)
        if self.k0 is None:
            return
        x, y = sample["x_mm"], sample["y_mm"]
        if not (math.isfinite(x) and math.isfinite(y)):
            return                                 # no position yet: the histories stay zero
        rx, ry = self._r(sample.k - self.k0)
        self.ex = [rx - x] * 3
        self.ey = [ry - y] * 3
        if sample.applied:
            ax, ay = sample.applied[0], sample.applied[1]
            self.ux, self.uy = [ax, ax], [ay, ay]
        self.zx, self.zy = [rx - x] * 3 + [0.0], [ry - y] * 3 + [0.0]
        self.asked = [self.ux[0], self.uy[0]]
        self.px.reset(x, self.ux[0])
        self.py.reset(y, self.uy[0])

    def stats(self) -> dict:
        return {"saturated_commands": self.saturated, "apex_samples": self.apex_samples,
                "predicted_positions": self.px.predicted + self.py.predicted}

    def _lists(self) -> None:
        """The reference as Python lists and the part gains as rows of floats: the per-sample
        arithmetic on Python floats (numpy scalars cost ~10x as much per operation)."""
        ref = self.ref
        self._rx, self._ry = ref.x.tolist(), ref.y.tolist()
        self._th, self._rho, self._part = ref.theta.tolist(), ref.rho.tolist(), [int(p) for p in ref.part]
        self._part_rows = {i: (tuple(K[0].tolist()), tuple(K[1].tolist())) for i, K in self.part_gain.items()}

    def _r(self, i: int) -> tuple[float, float]:
        n = len(self._rx)
        i = 0 if i < 0 else (n - 1 if i >= n else i)
        return self._rx[i], self._ry[i]

    def aggregation(self, i: int, ex: float, ey: float) -> tuple[float, float]:
        n = len(self._rx)
        j = min(max(i, 0), n - 1)
        if self._apex:
            # the tool p = r - e is past a corner when it is beyond the end of the edge it left and
            # short of the start of the next (or past the path's end): its nearest point of the path
            # is the apex A, and the contour error is |p - A|. Linearised: eps = n.(p - A), n the
            # unit vector from A to the tool, so c = -n on e = r - p (|c| = 1, the table's range)
            self._apex_on = False
            part = self._part[j]
            px, py = self._rx[j] - ex, self._ry[j] - ey
            corner = self._apex.get(part)
            if corner is not None:
                ax, ay, t1x, t1y, t2x, t2y = corner
                dx, dy = px - ax, py - ay
                if dx * t1x + dy * t1y > 0.0 and dx * t2x + dy * t2y < 0.0:
                    c = self._toward_apex(dx, dy)
                    if c is not None:
                        return c
            end = self._end
            if end is not None and part == end[0]:
                dx, dy = px - end[1], py - end[2]
                if dx * end[3] + dy * end[4] > 0.0:
                    c = self._toward_apex(dx, dy)
                    if c is not None:
                        return c
        th, rho = self._th[j], self._rho[j]
        if math.isinf(rho):
            return math.sin(th), -math.cos(th)
        return math.sin(th) + ex / (2 * rho), -(math.cos(th) + ey / (2 * rho))

    def _toward_apex(self, dx: float, dy: float) -> tuple[float, float] | None:
        """The apex law's c for the tool at (dx, dy) from the apex (None on the apex itself)."""
        d = math.sqrt(dx * dx + dy * dy)
        if d <= 1e-9:
            return None
        self._apex_on = True
        self.apex_samples += 1
        return -dx / d, -dy / d

    def gain(self, i: int, c: tuple[float, float]) -> np.ndarray:
        j = min(max(i, 0), len(self._part) - 1)
        K = self.part_gain.get(self._part[j])
        return K if K is not None else self.table.lookup(*c)

    def _gain_rows(self, i: int, c: tuple[float, float]) -> tuple:
        """:meth:`gain` as two rows of floats."""
        if self._apex_on:
            K = self.table.lookup(*c)
            return K[0].tolist(), K[1].tolist()
        j = min(max(i, 0), len(self._part) - 1)
        rows = self._part_rows.get(self._part[j])
        if rows is None:
            K = self.table.lookup(*c)
            rows = (K[0].tolist(), K[1].tolist())
        return rows

    def step(self, sample: Sample) -> list[float]:
        if self.k0 is None:
            self.k0 = sample.k
            self.px.reset(sample["x_mm"])
            self.py.reset(sample["y_mm"])
        elif sample.applied:
            # the history must hold what the DACs really did (late command held, safety), not
            # what this controller asked: otherwise the IMP's integral action winds up
            self.ux[0], self.uy[0] = sample.applied[0], sample.applied[1]
        i = sample.k - self.k0
        rx, ry = self._r(i)
        if self.settings.predict_stale:
            ex = rx - self.px.position(sample["x_mm"], sample.age("x_mm"), self.ux[0])
            ey = ry - self.py.position(sample["y_mm"], sample.age("y_mm"), self.uy[0])
        else:
            ex, ey = rx - sample["x_mm"], ry - sample["y_mm"]
        self.ex = [self.ex[1], self.ex[2], ex]
        self.ey = [self.ey[1], self.ey[2], ey]
        if self.law is not None:
            return self._smooth_step(i, ex, ey)
        c = self.aggregation(i, ex, ey)
        self.last_c = c
        kr0, kr1 = self._gain_rows(i, c)
        xb = self.ex + self.ey
        kx = sum(a * b for a, b in zip(kr0, xb))            # K @ xb, row by row
        ky = sum(a * b for a, b in zip(kr1, xb))
        u = []
        refs = (self._r(i + 1), self._r(i), self._r(i - 1), self._r(i - 2))
        for (a1, a2, a3), (b1, b2, b3), hist, kv, axis in ((self.ax, self.bx, self.ux, kx, 0), (self.ay, self.by, self.uy, ky, 1)):
            r1, r0, rm1, rm2 = (refs[0][axis], refs[1][axis], refs[2][axis], refs[3][axis])
            v = (r1 + a1 * r0 + a2 * rm1 + a3 * rm2 + kv - b2 * hist[0] - b3 * hist[1]) / b1
            lim = self.settings.limit_V
            if v > lim or v < -lim:
                v = lim if v > 0 else -lim
                self.saturated += 1
            hist[1], hist[0] = hist[0], v
            u.append(v)
        if i >= len(self._rx) - 1:
            self.done = True
        return u


    def _smooth_step(self, i: int, ex: float, ey: float) -> list[float]:
        """One sample of the smooth law (:class:`controllers.errorspace.SmoothLaw`): the observer
        takes this sample's measured errors (mm), the aggregation and the gain act on its
        estimate, the volts step by the ZPETC feed-forward plus ``-K z``, saturated; the observer
        then predicts the next sample with the feedback step the DAC really got."""
        lim = self.settings.limit_V
        zs = (self.zx, self.zy)
        for axis, (z, e, hist) in enumerate(((self.zx, ex, self.ux), (self.zy, ey, self.uy))):
            L = self._obs[axis][0]
            held = hist[0] - self.asked[axis]      # what the DAC held against what was asked (late, safe)
            if held:
                z[2] += self._obs[axis][2] * held  # the model's prediction with the volts the axis got
                z[3] += held
            innov = e - z[2]
            z[0] += L[0] * innov
            z[1] += L[1] * innov
            z[2] += L[2] * innov
        c = self.aggregation(i, self.zx[2], self.zy[2])
        self.last_c = c
        kr0, kr1 = self._gain_rows(i, c)
        zb = self.zx + self.zy
        n = len(self._rx)
        j = 0 if i < 0 else (n - 1 if i >= n else i)
        u = []
        for axis, row, hist in ((0, kr0, self.ux), (1, kr1, self.uy)):
            L, arow, b1n, duff, left = self._obs[axis]
            ff = duff[j] if 0 <= i < n else 0.0
            fr = self._fric[axis][j] if 0 <= i < n else 0.0     # cancels friction: not in the model's prediction
            v = hist[0] + ff + fr - sum(a * b for a, b in zip(row, zb))
            if v > lim or v < -lim:
                v = lim if v > 0 else -lim
                self.saturated += 1
            dfb = v - hist[0] - ff - fr
            z = zs[axis]
            nxt = arow[0] * z[0] + arow[1] * z[1] + arow[2] * z[2] + arow[3] * z[3] + b1n * dfb + (left[j] if 0 <= i < n else 0.0)
            z[0], z[1], z[2], z[3] = z[1], z[2], nxt, dfb
            hist[1], hist[0] = hist[0], v
            self.asked[axis] = v
            u.append(v)
        if i >= n - 1:
            self.done = True
        return u


@controller
class DecentralizedContour(HierarchicalContour):
    """The baseline of Papers I-II: the same optimal controller with q = 0 (no axis coupling)."""

    name = "decentralized"
    force_q_zero = True
