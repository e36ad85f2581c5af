"""Paper II: hierarchical optimal force-position control of micro end milling, and its
decentralized special case (q = 0).

Supervisory level: the reference feed from the desired maximum normal force per spindle
revolution ``force_ref_N`` at the spindle speed and depth of cut, by the identified force model
(eq. 18-20, :mod:`controllers.forcemodel`), fed to the constant-velocity interpolator.

Process level: the error-space law of Paper I (eq. 36 here, eq. 25 there; the same IMP model,
:mod:`controllers.errorspace`) with the force aggregation ``C(k) = [0 -c_x c_x 0 -c_y c_y]``
(eq. 24): ``c_x, c_y`` from the *measured* axis feeds of this sample (one-sample differences of the
positions, eq. 22), so the gain ``K_b(c_x, c_y)`` changes every sample and is read from the cached
gain table of ``hil build gains --controller milling`` (form ``force``, nodes uniform in
``asinh(c / c_scale)``: :class:`controllers.gains.Aggregation`). With q = 0 the gain does not
depend on C: one exact gain, no table.

A force cap (``force_cap_N``, off by default: not Paper II's). Where a stiff law saturates an
axis reversal, the axis lags and then overspeeds to catch up, and the force per tooth follows the
feed (``F ~ V^1.96``): depending on the instant the corner is turned, past the 100 N at which a
1 mm end mill breaks.
With a cap, the supervisory level also bounds each axis's command so that the axis model's speed
at the next sample keeps the vector feed at or below the model's feed for ``force_cap_N``
(``v' = p v + K (1 - p) u`` per axis, ``p = exp(-T / tau)``, the measured feeds of this sample);
only while the tool cuts. The commanded (capped) voltage goes into the law's history, as a clipped
one does. docs/paper2.md, the force cap.

The measured force is not an input: like the paper, the controller regulates the force through
the model and the axis feeds; the dynamometer is for the record (the metrics) and the tool-breakage
interlock. Paper II's weights: ``R_b = 1e3 I2``, ``Q_b = q_b I6``; its axis models (tau 9.94e-3 /
1.04e-2 s, K 1.88 / 1.76 (mm/s)/V).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hillink.protocol import RigInfo
from hilconf import derived, setting

from .base import ControllerError
from .contour import HierarchicalContour, PathFollower, VoltageLawSettings, smooth_law
from .errorspace import AxisModel, Weights
from .forcemodel import ForceModel, ForceModelError
from .gains import Aggregation, GainTable, law_gain
from .registry import controller
from .trajectories import Dwell, interpolate, tool_profile, with_cut_feed

PAPER2 = {"tau_x_s": 9.94e-3, "tau_y_s": 1.04e-2, "K_x": 1.88, "K_y": 1.76}
#: The table's c range covers the aggregation at this multiple of the drive's top speed (10 V * K).
C_MAX_MARGIN = 1.0
#: c_scale = |c| at the reference feed / this: nodes dense below ~5 % of the working value.
C_SCALE_DIVISOR = 20.0
#: Below this speed (mm/min) the tool is taken to stand still: c = 0.
V_MIN_MM_MIN = 1e-3


#: ``weights_unit``: the unit of the axis errors in ``x_b' Q_b x_b``. The force term (N) and the
#: input term (V) do not depend on it, so weights stated for errors in um are, in this project's
#: mm, ``q 1e-6, q_b, r_b 1e-6`` (the cost divided by 1e6: the same minimiser): :func:`weights`
_COST_SCALE = {"mm": 1.0, "um": 1e-6}
WEIGHTS_UNITS = tuple(_COST_SCALE)


def weights(s: "MillingSettings") -> Weights:
    """The bottom level's weights in this project's units (mm) for ``s``'s q, q_b, r_b as stated
    in ``s.weights_unit``."""
    k = _COST_SCALE[s.weights_unit]
    return Weights(s.q * k, s.q_b, s.r_b * k)


@dataclass(frozen=True)
class MillingSettings(VoltageLawSettings):
    """contour: ``diamond`` or a G-code file; force_ref_N: the desired maximum normal force per
    revolution (Paper II: 30 N); spindle_rpm, depth_of_cut_mm: the cut (must be the rig's); model:
    the force model (a rig name: its ``hil identify milling`` artifact, or a .json file); q, q_b,
    r_b: the weights (Paper II: R_b = 1e3 I2); the axis models (default Paper II's); grid: gain-table
    nodes per side."""

    contour: str = setting("diamond", doc="diamond, or a G-code file")
    size_mm: float = setting(4.0, unit="mm", above=0.0, maxval=1000.0, doc="the diamond's size (left-right diagonal)")
    force_ref_N: float = setting(30.0, unit="N", above=0.0, maxval=1000.0, doc="desired max normal force per revolution")
    force_cap_N: float = setting(0.0, unit="N", minval=0.0, maxval=1000.0,
                                 doc="bound the feed so the model's force stays below this (0: off, Paper II; "
                                     "above force_ref_N)")
    spindle_rpm: float = setting(7000.0, unit="rpm", above=0.0, maxval=200_000.0, doc="spindle speed (the rig's)")
    depth_of_cut_mm: float = setting(0.5, unit="mm", above=0.0, maxval=20.0, doc="depth of cut (the rig's)")
    model: str = setting("cnc-milling-virtual", doc="force model: a rig name (hil identify milling --rig) or a .json file")
    settle_s: float = setting(0.3, unit="s", minval=0.0, maxval=600.0, doc="time held at the path's end")
    q: float = setting(1e-3, minval=0.0, maxval=1e6, doc="weight of the force error (0: decentralized)")
    q_b: float = setting(1.0, above=0.0, maxval=1e6, doc="weight of the axis errors, Q_b = q_b I6")
    r_b: float = setting(1e3, above=0.0, maxval=1e9, doc="weight of the inputs, R_b = r_b I2 (Paper II: 1e3)")
    weights_unit: str = setting("mm", choices=WEIGHTS_UNITS,
                                doc="the position unit q_b weighs the axis errors in: mm (this project's) or um "
                                    "(a reading of Paper II's unstated units, docs/paper2.md: the force-error trend of "
                                    "its Table 1)")
    tau_x_s: float = setting(PAPER2["tau_x_s"], unit="s", above=0.0, maxval=10.0, doc="x axis time constant")
    tau_y_s: float = setting(PAPER2["tau_y_s"], unit="s", above=0.0, maxval=10.0, doc="y axis time constant")
    K_x: float = setting(PAPER2["K_x"], unit="mm/s/V", above=0.0, maxval=1e4, doc="x axis gain")
    K_y: float = setting(PAPER2["K_y"], unit="mm/s/V", above=0.0, maxval=1e4, doc="y axis gain")
    T: float = setting(1e-3, unit="s", above=0.0, maxval=1.0, doc="sample period (must be the rig's)")
    grid: int = setting(61, unit="nodes", minval=5, maxval=401, doc="gain-table nodes per side")
    limit_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="output saturation")
    predict_stale: bool = setting(True, doc="carry a late or lost position forward with the axis model")
    smoothing: float = setting(1.0, above=0.0, maxval=1e6,
                               doc="smooth law: the weight of a volt step in units of r_b on (b1'+b2') du "
                                   "(1: the paper's cost at low frequency; Paper II's default, Paper I's is 8)")
    speed_mm_s: float = derived(0.0, doc="the reference feed from force_ref_N (eq. 18-20), mm/s")


#: the settings a milling gain table depends on (with the force model, through c_max and c_scale)
MILLING_TABLE_SETTINGS = ("q", "q_b", "r_b", "weights_unit", "tau_x_s", "tau_y_s", "K_x", "K_y", "T", "grid", "model",
                          "force_ref_N", "spindle_rpm", "depth_of_cut_mm", "voltage_law", "smoothing")


#: The outputs of a milling rig besides u_x, u_y (``CNC_SPINDLE``): the spindle drive and the Z stage.
TOOLHEAD_OUTPUTS = ("u_spindle", "u_z")


def check_program_spindle(path, spindle_rpm: float) -> None:
    """A G-code program's spindle speed (M3 S...) must be the one the cut runs at: the force model
    and the gain table are for one speed, so one speed per program, told to the controller (and to
    a virtual rig)."""
    prog = getattr(path, "program", None)
    speeds = prog.spindle_speeds() if prog is not None else set()
    if len(speeds) > 1:
        raise ControllerError(f"the program runs the spindle at {', '.join(f'{v:g}' for v in sorted(speeds))} rpm: "
                              f"the milling controller takes one speed per program (its force model's feed and "
                              f"its gain table are for one cut)")
    if speeds and abs(next(iter(speeds)) - spindle_rpm) > 1e-6:
        raise ControllerError(f"the program's spindle speed S{next(iter(speeds)):g} is not spindle_rpm = {spindle_rpm:g}")


def program_depth(path, surface_z_mm: float) -> float | None:
    """The depth of cut (mm below ``surface_z_mm``) of a program's level cuts (None: no Z words,
    or no level cut); several depths are refused, naming their lines: the force model's feed and
    the gain table are for one depth per run. A ramp (a cut whose Z changes along it) is cut at the
    feed of the full depth: less chip than the reference force's, never more."""
    if path.z_mm is None:
        return None
    depths: dict[float, int] = {}
    lines = getattr(path.program, "part_lines", None) or []
    for i, (p, (z0, z1)) in enumerate(zip(path.parts, path.z_mm)):
        if i in path.travel or isinstance(p, Dwell) or z1 is None or z0 != z1:
            continue
        depths.setdefault(round(surface_z_mm - z1, 9), lines[i] if i < len(lines) else 0)
    if len(depths) > 1:
        raise ControllerError("the program cuts at " + ", ".join(f"{d:g} mm (line {ln})" for d, ln in sorted(depths.items()))
                              + " deep: the milling controller takes one depth per program (its force model's feed "
                                "and its gain table are for one cut)")
    return next(iter(depths)) if depths else None


def toolhead_volts(name: str, values, zero: float, per_V: float, unit: str, lo_V: float, hi_V: float, rig: str):
    """An output of the toolhead in volts, ``(values - zero) / per_V``: the program's spindle speed
    (rpm) or Z (mm, ``zero`` the stock's top); refused when it leaves the output's [lo_V, hi_V]."""
    v = (values - zero) / per_V
    lo, hi = float(v.min()), float(v.max())
    if lo < lo_V - 1e-9 or hi > hi_V + 1e-9:
        what = "spindle speed" if unit == "rpm" else "Z"
        raise ControllerError(f"the program's {what} reaches {(lo if lo < lo_V - 1e-9 else hi) * per_V + zero:g} {unit}; "
                              f"{name} spans [{lo_V * per_V + zero:g}, {hi_V * per_V + zero:g}] {unit} on rig {rig}")
    return v


def check_force_cap(s: MillingSettings) -> None:
    """A force cap is 0 (off) or above the reference: below it the cap would hold the feed under
    the reference feed, a force error for good."""
    if s.force_cap_N and s.force_cap_N <= s.force_ref_N:
        raise ControllerError(f"force_cap_N = {s.force_cap_N:g} N: must be above force_ref_N = {s.force_ref_N:g} N "
                              "(or 0: no cap)")


def load_model(s: MillingSettings) -> ForceModel:
    try:
        m = ForceModel.load(s.model)
        m.check_process(s.spindle_rpm, s.depth_of_cut_mm)
    except ForceModelError as exc:
        raise ControllerError(str(exc)) from None
    return m


def reference_feed_mm_s(s: MillingSettings, m: ForceModel) -> float:
    """The interpolator's feed (mm/s) for ``force_ref_N`` (eq. 18-20)."""
    try:
        return m.feed_for(s.force_ref_N, s.spindle_rpm, s.depth_of_cut_mm) / 60.0
    except ForceModelError as exc:
        raise ControllerError(str(exc)) from None


def table_inputs(s: MillingSettings, m: ForceModel) -> tuple[AxisModel, AxisModel, Weights, int, Aggregation]:
    """What the milling gain table is built from: the axis models, the weights, the grid, and the
    aggregation's range (the model's |c| at the drive's top speed, 10 V * K)."""
    mx, my = AxisModel(s.tau_x_s, s.K_x, s.T), AxisModel(s.tau_y_s, s.K_y, s.T)
    v_top = C_MAX_MARGIN * s.limit_V * max(s.K_x, s.K_y) * 60.0                      # mm/min
    c_max = m.c_at(v_top, s.spindle_rpm, s.depth_of_cut_mm, s.T)
    c_ref = m.c_at(reference_feed_mm_s(s, m) * 60.0, s.spindle_rpm, s.depth_of_cut_mm, s.T)
    agg = Aggregation("force", float(f"{c_max:.6g}"), float(f"{c_ref / C_SCALE_DIVISOR:.6g}"))
    return mx, my, weights(s), s.grid, agg


def build_command(s: MillingSettings) -> str:
    d = MillingSettings()
    sets = " ".join(f"--set {k}={getattr(s, k)!r}" for k in MILLING_TABLE_SETTINGS if getattr(s, k) != getattr(d, k))
    return f"hil build gains --controller milling {sets}".rstrip()


@controller
class HierarchicalMilling(HierarchicalContour):
    """Paper II: hierarchical force-position control of micro end milling (force and axis errors weighed by q, q_b)"""

    name = "milling"
    Settings = MillingSettings
    force_q_zero = False

    def __init__(self, settings=None):
        s = settings if settings is not None else MillingSettings()
        if s.q_b <= 0 or s.r_b <= 0 or s.q < 0:
            raise ControllerError("q >= 0, q_b > 0 and r_b > 0 are needed for the DARE")
        self.model = load_model(s)
        s = replace(s, speed_mm_s=reference_feed_mm_s(s, self.model))
        PathFollower.__init__(self, s)
        check_program_spindle(self.path, s.spindle_rpm)
        depth = program_depth(self.path, s.surface_z_mm)
        if depth is not None and abs(depth - s.depth_of_cut_mm) > 1e-9:
            raise ControllerError(f"the program cuts {depth:g} mm deep (Z{s.surface_z_mm - depth:g}); "
                                  f"depth_of_cut_mm = {s.depth_of_cut_mm:g}")
        # the supervisory level sets the feed of every cut (a program's F on cutting moves is overridden)
        self.path = with_cut_feed(self.path, s.speed_mm_s)
        self.ref = interpolate(self.path, s.T, s.settle_s)
        # what the program asks of the spindle and Z, per sample (commanded where the rig has them)
        self.z_ref_mm, self.rpm_ref = tool_profile(self.path, self.ref, s.surface_z_mm - s.depth_of_cut_mm, s.spindle_rpm)
        # the force is weighed only where the reference cuts: not in travel, nor while a plunge or a
        # retract has the tool above the stock (the axes may still be slowing from a rapid there)
        below = self.z_ref_mm < s.surface_z_mm
        cut = below if self.ref.cutting is None else (self.ref.cutting & below)
        self._cut = None if cut.all() else cut.tolist()
        self.law = smooth_law(s)
        self.q = 0.0 if self.force_q_zero else s.q
        mx, my, w, n, agg = table_inputs(replace(s, q=self.q), self.model)
        self.mx, self.my, self.w = mx, my, w
        self.table = None
        if self.q > 0:
            self.table = GainTable.load(mx, my, w, n, agg, self.law)
            if self.table is None:
                raise ControllerError(f"no milling gain table for these settings in {GainTable.path_for(mx, my, w, n, agg, self.law).parent}; "
                                      f"build it first: {build_command(s)}")
            self.part_gain = {}
        else:
            K0 = law_gain(mx, my, w, 0.0, 0.0, "force", self.law)     # q = 0: the gain does not depend on C
            self.part_gain = {i: K0 for i in range(len(self.path.parts))}
        self._apex, self._end, self._apex_on, self.apex_samples = {}, None, False, 0   # Paper I's corner law: not here
        self._G = self.model.aggregation_gain(s.spindle_rpm, s.depth_of_cut_mm, s.T)
        self._b1m1 = self.model.b1 - 1.0
        self._vk = 60.0 / s.T                       # mm per sample -> mm/min
        self._F1 = self.model.K1 * self.model.spindle_factor(s.spindle_rpm) * self.model.depth_factor(s.depth_of_cut_mm)
        self._trace = [0.0, 0.0, 0.0]
        # the force cap: the feed (mm/s) at force_cap_N, and per axis (p, K (1 - p)) of v' = p v + K (1 - p) u
        check_force_cap(s)
        self._v_cap = self.model.feed_for(s.force_cap_N, s.spindle_rpm, s.depth_of_cut_mm) / 60.0 if s.force_cap_N else 0.0
        self._drive = tuple((m.p, m.K * (1.0 - m.p)) for m in (mx, my))
        self._cutting = True
        self.capped = 0
        self.ax, self.bx = mx.a, mx.b
        self.ay, self.by = my.a, my.b
        self._lists()
        self._smooth_setup()

    toolhead_outputs = TOOLHEAD_OUTPUTS

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        self.feed = (0.0, 0.0)
        self._tool_cols = self._toolhead_columns(rig)

    def _toolhead_columns(self, rig: RigInfo) -> list[list[float]]:
        """The spindle and Z commands per sample, V, in the rig's output order (none on a rig
        without them: the spindle and the depth are then the rig's own, as in Paper II)."""
        extra = rig.output_names[2:]
        if not extra:
            return []
        if sorted(extra) != sorted(TOOLHEAD_OUTPUTS):
            raise ControllerError(f"rig {rig.name}: a milling rig commands both {' and '.join(TOOLHEAD_OUTPUTS)} or "
                                  f"neither; it has {', '.join(extra)}")
        scales = rig.parameters.get("output_scales", {})
        s = self.settings
        want = {"u_spindle": ("rpm", self.rpm_ref, 0.0), "u_z": ("mm", self.z_ref_mm, s.surface_z_mm)}
        cols = []
        for name in extra:
            unit, values, zero = want[name]
            sc = scales.get(name)
            if not sc or sc.get("unit") != unit or not sc.get("per_V"):
                raise ControllerError(f"rig {rig.name}: output {name} has no scale in {unit} per V (its dac driver's "
                                      f"per_V and per_V_unit = \"{unit}\")")
            out = rig.output(name)
            cols.append(toolhead_volts(name, values, zero, float(sc["per_V"]), unit, out.minimum, out.maximum, rig.name).tolist())
        return cols

    def step(self, sample) -> list[float]:
        u = super().step(sample)
        if self._v_cap and self._cutting:
            self._cap(u)
        cols = self._tool_cols
        if cols:
            n = len(cols[0])
            i = sample.k - self.k0
            i = 0 if i < 0 else (n - 1 if i >= n else i)
            for c in cols:
                u.append(c[i])
        return u

    def _cap(self, u: list[float]) -> None:
        """Bound u_x, u_y (in place, and in the law's history) so the axis model's speed at the next
        sample keeps the vector feed within the cap's: each axis gets what the other's measured
        speed leaves of it."""
        vx, vy = self.feed[0] / 60.0, self.feed[1] / 60.0          # mm/s, this sample's measured feeds
        cap2 = self._v_cap * self._v_cap
        u[0] = self._bound(u[0], vx, cap2 - vy * vy, self._drive[0], self.ux)
        u[1] = self._bound(u[1], vy, cap2 - vx * vx, self._drive[1], self.uy)

    def _bound(self, w: float, v: float, room: float, drive: tuple, hist: list) -> float:
        """One axis's command ``w`` (V) bounded so that ``|p v + g w| <= sqrt(room)`` (mm/s)."""
        p, g = drive
        vm = math.sqrt(room) if room > 0.0 else 0.0
        hi = (vm - p * v) / g
        lo = (-vm - p * v) / g
        if w > hi or w < lo:
            w = hi if w > hi else lo
            hist[0] = w
            self.capped += 1
        return w

    def aggregation(self, i: int, ex: float, ey: float) -> tuple[float, float]:
        """(c_x, c_y) of eq. (24), N/mm, from this sample's measured axis feeds:
        ``x(k) - x(k-1) = r(k) - r(k-1) - (e(k) - e(k-1))`` (eq. 22). Zero in travel (the tool
        above the part: no chip, no force to weigh)."""
        cut = self._cut
        if cut is not None and not cut[0 if i < 0 else (len(cut) - 1 if i >= len(cut) else i)]:
            self.feed = (0.0, 0.0)
            self._cutting = False
            return 0.0, 0.0
        self._cutting = True
        r0x, r0y = self._r(i)
        r1x, r1y = self._r(i - 1)
        # the smooth law's observer estimates the errors below a count: its feed is not differenced counts
        ex, ey = (self.zx, self.zy) if self.law is not None else (self.ex, self.ey)
        vx = (r0x - r1x - (ex[2] - ex[1])) * self._vk     # mm/min
        vy = (r0y - r1y - (ey[2] - ey[1])) * self._vk
        self.feed = (vx, vy)
        V = math.sqrt(vx * vx + vy * vy)
        if V < V_MIN_MM_MIN:
            return 0.0, 0.0
        g = self._G * V ** self._b1m1 / V
        return g * vx, g * vy

    def _gain_rows(self, i: int, c: tuple[float, float]) -> tuple:
        if self.table is None:
            return super()._gain_rows(i, c)
        K = self.table.lookup(c[0], c[1])
        return K[0].tolist(), K[1].tolist()

    def trace_names(self) -> tuple[str, ...]:
        return ("c_x_N_per_mm", "c_y_N_per_mm", "model_force_N")

    def trace(self) -> list[float]:
        """c_x, c_y (N/mm) and the model's F_n^max (N) at this sample's measured feed."""
        vx, vy = self.feed
        V = math.sqrt(vx * vx + vy * vy)
        self._trace[0], self._trace[1] = self.last_c
        self._trace[2] = self._F1 * V ** self.model.b1
        return self._trace

    def stats(self) -> dict:
        d = super().stats()
        d["reference_feed_mm_s"] = round(self.settings.speed_mm_s, 6)
        if self._v_cap:
            d["force_cap_feed_mm_s"] = round(self._v_cap, 6)
            d["capped_commands"] = self.capped
        return d


@controller
class DecentralizedMilling(HierarchicalMilling):
    """The baseline of Paper II: the same optimal milling controller with q = 0 (no force aggregation)"""

    name = "milling-decentralized"
    force_q_zero = True
