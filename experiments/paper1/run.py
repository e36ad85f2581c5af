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

from controllers.gcode import load_path
from controllers.trajectories import interpolate
from hilconf.arguments import RUN, add, rig
from hiltools import launch

from ..cnc import check_path_fits, gcode_offsets, metrics, offsets_setting, voltage_law_argument
from ..gaintables import ensure_gains
from ..registry import Experiment, experiment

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
    voltage_law: str = "paper"
    coulomb_mm_s: tuple | None = None          # (x, y): the smooth law's friction feed-forward (hil identify cnc)

    def controller_settings(self, offsets: dict | None = None) -> list[str]:
        s = [f'contour="{self.contour}"', f"speed_mm_s={self.speed_mm_s}", f"size_mm={self.size_mm}"]
        if self.controller == "hierarchical" and self.corner_law != "eq26":
            s.append(f'corner_law="{self.corner_law}"')
        if offsets:
            s.append(offsets_setting(offsets))
        if self.controller != "ccc" and self.voltage_law != "paper":
            s.append(f'voltage_law="{self.voltage_law}"')
            if self.coulomb_mm_s:
                s += [f"coulomb_x_mm_s={self.coulomb_mm_s[0]}", f"coulomb_y_mm_s={self.coulomb_mm_s[1]}"]
        if self.controller != "ccc":
            if self.q is not None:
                s.append(f"q={self.q}")
            if self.q_b is not None:
                s.append(f"q_b={self.q_b}")
            s.append(f"r_b={self.r_b}")
        return s


def run(spec: RunSpec) -> dict:
    if spec.controller not in CONTROLLERS:
        raise ValueError(f"controller {spec.controller!r} is not allowed; allowed: {', '.join(CONTROLLERS)}")
    if spec.coulomb_mm_s and (spec.voltage_law != "smooth" or spec.controller == "ccc"):
        raise ValueError("--coulomb: the friction feed-forward is the smooth law's (--voltage-law smooth, with the "
                         "hierarchical or decentralized controller)")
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
             voltage_law=spec.voltage_law if spec.controller != "ccc" else None,
             coulomb_mm_s=list(spec.coulomb_mm_s) if spec.coulomb_mm_s else None,
             speed_mm_s=spec.speed_mm_s, size_mm=spec.size_mm, rig=spec.rig, mode=spec.mode,
             record=spec.record, bus_log=spec.bus_log)
    return m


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
        voltage_law_argument(r, "(25)")
        r.add_argument("--coulomb", type=float, nargs=2, default=None, metavar=("X_MM_S", "Y_MM_S"),
                       help="with --voltage-law smooth: each axis's Coulomb friction to feed forward where the "
                            "reference reverses, mm/s (hil identify cnc's coulomb_mm_s; default none)")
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
                        tuple(args.overrides), args.record, args.corner_law, args.bus_log, args.voltage_law,
                        tuple(args.coulomb) if args.coulomb else None))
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
    for out, f in (m.get("smoothness") or {}).items():
        c = f["steady"]
        print(f"  {out} steady   step RMS {c['step_rms_V']} V, reversing steps {c['reversing_steps']}, "
              f"power above fs/4 {c['power_above_quarter_fs']} ({m.get('voltage_law') or 'ccc'} law)")
