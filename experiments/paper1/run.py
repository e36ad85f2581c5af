"""``hil run contour``: one Paper I contouring run through the gateway, and its metrics.

Metrics come from the gateway's record (what the rig did), not from the controller:

- ``ex``, ``ey``: the axial errors ``r(k) - x(k)`` against the same constant-velocity reference the
  controller tracks (the reference starts at the first sample the gateway recorded);
- ``contour``: the true shortest distance from the measured position to the path geometry
  (:meth:`controllers.trajectories.Path.distance`), not the controller's estimate;
- ``contour_estimate``: Paper I's own contour error, eq. (26) on lines (the distance to the line of
  the segment being tracked) and eq. (27) on curves, from the recorded axial errors. It is what
  the hierarchical controller minimises, and what differs from ``contour`` at a sharp corner:
  past the diamond's 40 deg apex the true distance is at least the x overshoot, while the
  estimate measures the distance to the next edge's (infinite) line.

Windows (samples at T = 1 ms):

- ``max_transient_um``: over the whole run;
- ``corners`` (paths with corners): from the sample the reference turns the corner to 300 ms after
  it (``CORNER_WINDOW_S``); ``right``, ``top``, ``bottom`` of the diamond, and ``left``, where it
  arrives and stops;
- ``steady_rms_um``: every sample while the reference moves, except the first 300 ms
  (``START_S``), 50 ms before to 300 ms after each corner or axis reversal of the reference
  (``BEFORE_S``, ``AFTER_S``), and everything after the path's end.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from controllers.gcode import load_path
from controllers.trajectories import interpolate
from drivers.machines import need
from hilconf.arguments import RUN, add, rig
from hiltools import launch
from hiltools.records import load

from ..gaintables import ensure_gains
from ..registry import Experiment, experiment

CORNER_WINDOW_S = 0.3
START_S = 0.3
BEFORE_S = 0.05
AFTER_S = 0.3
CONTROLLERS = ("hierarchical", "decentralized", "ccc")

#: Paper I's cases: I-V on the diamond, VI-X on the freeform, the same (q, q_b) in the same order.
CASES = {
    "I": (1e-3, 0.1), "II": (1e-2, 0.1), "III": (0.1, 0.1), "IV": (0.1, 1e-2), "V": (0.1, 1e-3),
    "VI": (1e-3, 0.1), "VII": (1e-2, 0.1), "VIII": (0.1, 0.1), "IX": (0.1, 1e-2), "X": (0.1, 1e-3),
}
DIAMOND_CASES = ("I", "II", "III", "IV", "V")
FREEFORM_CASES = ("VI", "VII", "VIII", "IX", "X")


@dataclass
class RunSpec:
    contour: str = "diamond"
    controller: str = "hierarchical"
    q: float | None = None
    q_b: float | None = None
    r_b: float = 8.0
    speed_mm_s: float = 8.0
    size_mm: float = 10.0
    rig: str = "cnc-virtual"
    mode: str = "lockstep"
    overrides: tuple = ()
    record: str | None = None
    corner_law: str = "eq26"
    bus_log: str | None = None

    def controller_settings(self, offsets: dict | None = None) -> list[str]:
        s = [f'contour="{self.contour}"', f"speed_mm_s={self.speed_mm_s}", f"size_mm={self.size_mm}"]
        if self.controller == "hierarchical" and self.corner_law != "eq26":
            s.append(f'corner_law="{self.corner_law}"')
        if offsets:
            s.append(offsets_setting(offsets))
        if self.controller != "ccc":
            if self.q is not None:
                s.append(f"q={self.q}")
            if self.q_b is not None:
                s.append(f"q_b={self.q_b}")
            s.append(f"r_b={self.r_b}")
        return s


def offsets_setting(offsets: dict) -> str:
    """The work offsets as a controller's ``--set`` value (an inline TOML table)."""
    return "work_offsets_mm={" + ", ".join(f"{k} = [{v[0]}, {v[1]}]" for k, v in offsets.items()) + "}"


def gcode_offsets(rig) -> dict:
    """The rig's G-code work offsets (``[gcode] work_offsets_mm = { G54 = [x, y], ... }``), checked."""
    table = rig.data.get("gcode", {})
    bad = set(table) - {"work_offsets_mm"}
    if bad:
        raise ValueError(f"rig {rig.name}: [gcode] {sorted(bad)[0]}: unknown key; allowed: work_offsets_mm")
    offsets = table.get("work_offsets_mm", {})
    allowed = {f"G{n}" for n in range(54, 60)}
    out = {}
    for k, v in offsets.items():
        if k not in allowed:
            raise ValueError(f"rig {rig.name}: [gcode] work_offsets_mm.{k}: allowed G54-G59")
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(c, (int, float)) for c in v)):
            raise ValueError(f"rig {rig.name}: [gcode] work_offsets_mm.{k} = {v!r}: expected [x_mm, y_mm]")
        out[k] = (float(v[0]), float(v[1]))
    return out


def check_path_fits(rig, ref) -> None:
    """Refuse a path that leaves the rig's soft limits, or a rig without the two axes, before
    anything moves (the run would only trip soft_limit)."""
    try:
        need("cnc", {s.name: s.kind for s in rig.drivers.specs}, "a contour run")
    except ValueError as exc:
        raise ValueError(f"rig {rig.name} ({rig.machine}): {exc}") from None
    for lim in rig.safety.of_kind("soft_limits"):
        for axis, pos in (("x", ref.x), ("y", ref.y)):
            if axis in lim.limits_mm:
                lo, hi = lim.limits_mm[axis]
                if pos.min() < lo or pos.max() > hi:
                    raise ValueError(f"the path runs {axis} over [{pos.min():.3f}, {pos.max():.3f}] mm, outside the rig's "
                                     f"soft limits [{lo:g}, {hi:g}] mm; make it smaller (--size) or move it")


def run(spec: RunSpec) -> dict:
    if spec.controller not in CONTROLLERS:
        raise ValueError(f"controller {spec.controller!r} is not allowed; allowed: {', '.join(CONTROLLERS)}")
    rig, over = launch.load_private(spec.rig, list(spec.overrides), "contour")
    offsets = gcode_offsets(rig)
    gw_extra = launch.bus_log_args(spec.bus_log)
    path = load_path(spec.contour, spec.size_mm, spec.speed_mm_s, work_offsets_mm=offsets)   # refused before anything starts
    ref = interpolate(path)
    check_path_fits(rig, ref)
    if spec.controller == "hierarchical":             # the off-line artifact first, with progress
        ensure_gains(spec.controller_settings())
    m, _ = launch.recorded_run(
        "contour", spec.record,
        lambda record: launch.run_session(rig, spec.rig, over, spec.mode, record, len(ref) * ref.T, spec.controller,
                                          spec.controller_settings(offsets), start_devices=launch.is_virtual(rig),
                                          gateway_extra=gw_extra),
        lambda record: metrics(record, path, ref))
    m.update(controller=spec.controller, contour=spec.contour, q=spec.q, q_b=spec.q_b, r_b=spec.r_b,
             corner_law=spec.corner_law if spec.controller == "hierarchical" else None,
             speed_mm_s=spec.speed_mm_s, size_mm=spec.size_mm, rig=spec.rig, mode=spec.mode,
             record=spec.record, bus_log=spec.bus_log)
    return m


def windows(ref, k: np.ndarray) -> tuple[dict, np.ndarray]:
    """Corner windows and the steady-state mask over the record's samples ``k`` (from 0)."""
    T = ref.T
    events = dict(ref.corner_k)
    # axis reversals of the reference (corners of the diamond are reversals too)
    vx = np.diff(ref.x[:ref.moving_samples])
    vy = np.diff(ref.y[:ref.moving_samples])
    rev = []
    for v in (vx, vy):
        sgn = np.sign(np.where(np.abs(v) < 1e-12, 0, v))
        nz = np.nonzero(sgn)[0]
        flips = nz[1:][sgn[nz[1:]] != sgn[nz[:-1]]]
        rev.extend(int(i) for i in flips)
    steady = (k * T >= START_S) & (k < ref.moving_samples)
    for kc in list(events.values()) + rev:
        steady &= ~((k >= kc - BEFORE_S / T) & (k <= kc + AFTER_S / T))
    return events, steady


def metrics(record: str, path, ref, corner_window_s: float = CORNER_WINDOW_S) -> dict:
    r = load(record)
    # the controller's reference starts at the first sample it commanded (in realtime the gateway
    # may run, outputs safe, before the controller connects): judge from there
    commanded = np.nonzero(np.all(np.isfinite(r["requested"]), axis=1))[0]
    i0 = int(commanded[0]) if len(commanded) else 0
    r = {key: (v[i0:] if isinstance(v, np.ndarray) and len(v) == len(r["k"]) else v) for key, v in r.items()}
    names = r["signal_names"]
    x = r["signals"][:, names.index("x_mm")]
    y = r["signals"][:, names.index("y_mm")]
    k = r["k"] - r["k"][0]
    idx = np.clip(k, 0, len(ref.x) - 1)
    ex = ref.x[idx] - x
    ey = ref.y[idx] - y
    cont = path.distance(np.c_[x, y])
    th = ref.theta[idx]
    rho = ref.rho[idx]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.isinf(rho), 0.0, 1.0 / rho)
    est = (np.sin(th) + ex * inv / 2) * ex - (np.cos(th) + ey * inv / 2) * ey      # eq. (26)-(27)
    events, steady = windows(ref, k)
    # a G-code program's travel (the tool above the part) is not contour: it is left out of every figure
    cut = ref.cutting[idx] if ref.cutting is not None else np.ones(len(k), bool)
    steady &= cut
    um = 1e3

    def mx(a, mask=None):
        a = np.abs(a if mask is None else a[mask])
        return round(float(a.max()) * um, 4) if len(a) else None

    def rms(a, mask):
        a = a[mask]
        return round(float(np.sqrt(np.mean(a * a))) * um, 4) if len(a) else None

    corners = {}
    for name, kc in events.items():
        w = (k >= kc) & (k <= kc + corner_window_s / ref.T) & cut
        corners[name] = {"ex": mx(ex, w), "ey": mx(ey, w), "contour": mx(cont, w), "contour_estimate": mx(est, w)}
    u = r["applied"]
    sat = np.any(np.abs(u) >= 9.999, axis=1)
    return {
        "max_transient_um": {"ex": mx(ex, cut), "ey": mx(ey, cut), "contour": mx(cont, cut), "contour_estimate": mx(est, cut)},
        "corners": corners,
        "steady_rms_um": {"ex": rms(ex, steady), "ey": rms(ey, steady), "contour": rms(cont, steady),
                          "contour_estimate": rms(est, steady)},
        "steady_samples": int(steady.sum()),
        "travel_samples": int((~cut).sum()),
        "saturated_fraction": round(float(sat.mean()), 5),
        "samples": int(len(k)),
        "missed_commands": int(r["missed"].sum()),
        "faults": sorted({e["kind"] for e in r["events"] if e["latched"]}),
        "realtime_factor": round(float(r["t_s"][-1] - r["t_s"][0]) / max(1e-9, float(r["wall_s"][-1] - r["wall_s"][0])), 2),
        "record": record,
    }


@experiment
class RunContour(Experiment):
    """One Paper I run: gateway, virtual CNC and controller as three processes; metrics from the record"""

    verb, name = "run", "contour"

    def add_arguments(self, r):
        r.add_argument("--contour", default="diamond", help="diamond, freeform or a G-code file (default diamond)")
        r.add_argument("--controller", default="hierarchical", choices=CONTROLLERS)
        r.add_argument("--q", type=float, default=None, help="contour weight (default: case I, 1e-3; 0 for decentralized)")
        r.add_argument("--qb", type=float, default=None, help="axial weight q_b (default 0.1)")
        r.add_argument("--rb", type=float, default=8.0, help="control weight r_b (default 8, Paper I)")
        r.add_argument("--corner-law", choices=("eq26", "apex"), default="eq26",
                       help="eq26: Paper I's aggregation (the reproduction); apex: the distance to a sharp corner's "
                            "apex while the tool is past it (docs/paper1.md)")
        r.add_argument("--speed", type=float, default=8.0, help="feed, mm/s (default 8)")
        r.add_argument("--size", type=float, default=10.0, help="path size, mm (default 10)")
        add(r, rig("cnc-virtual"), RUN)
        r.add_argument("--bus-log", default=None, metavar="FILE",
                       help="the gateway's log of every frame (.log candump -L, .asc, .blf; docs/tools.md)")
        r.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        import json
        launch.show_progress(not args.json, "hil run contour")
        q = args.q
        if q is None:
            q = 0.0 if args.controller == "decentralized" else (1e-3 if args.controller == "hierarchical" else None)
        qb = args.qb if args.qb is not None else (0.1 if args.controller != "ccc" else None)
        m = run(RunSpec(args.contour, args.controller, q, qb, args.rb, args.speed, args.size, args.rig, args.mode,
                        tuple(args.overrides), args.record, args.corner_law, args.bus_log))
        if args.json:
            print(json.dumps(m, indent=2, default=str))
        else:
            print_run(m)
        if m["faults"]:       # exit 1: a fault latched during the run
            print(f"hil run contour: faults latched during the run: {', '.join(m['faults'])}", file=sys.stderr)
            return 1
        return 0


def print_run(m: dict) -> None:
    t, s = m["max_transient_um"], m["steady_rms_um"]
    print(f"{m['controller']} on {m['contour']} (q = {m['q']}, q_b = {m['q_b']}): {m['samples']} samples, "
          f"{m['realtime_factor']}x real time, saturated {100 * m['saturated_fraction']:.1f} %, faults {m['faults'] or 'none'}")
    print(f"  max transient  ex {t['ex']} um, ey {t['ey']} um, contour {t['contour']} um (estimate {t['contour_estimate']})")
    for name, c in m["corners"].items():
        print(f"  {name:8s} corner  ex {c['ex']} um, ey {c['ey']} um, contour {c['contour']} um (estimate {c['contour_estimate']})")
    print(f"  steady RMS     ex {s['ex']} um, ey {s['ey']} um, contour {s['contour']} um")
