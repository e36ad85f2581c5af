"""Paper II's cases and one run: ``hil run milling`` (one hierarchical or decentralized run through
the gateway, metrics from the record).

**Metrics**, from the record:

- ``ex``, ``ey``, ``contour`` (um): as ``hil run contour`` (:func:`experiments.cnc.metrics`),
  against the reference at the feed the force model gives;
- ``force_error_N``: ``F_n^max(k) - force_ref_N``, with ``F_n^max(k)`` the largest lateral force
  the dynamometer measured over the revolution before k (so a stopped tool reads ``-force_ref_N``);
  ``model_force_error_N``: the same from the controller's model at the measured feed (its trace):
  Paper II's ``e_F``, what the controller regulates;
- ``right`` corner: maxima over ``CORNER_WINDOW_S`` from the sample the reference turns it;
  ``steady_rms``: as for Paper I (the first 0.3 s, each corner's window and the end excluded);
  ``max_force_N``: the largest lateral force sampled in the run.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass

import numpy as np

from controllers.base import parse_settings
from controllers.gcode import load_path
from controllers.milling import (
    TOOLHEAD_OUTPUTS,
    MillingSettings,
    check_force_cap,
    check_program_spindle,
    load_model,
    program_depth,
    reference_feed_mm_s,
    toolhead_volts,
)
from controllers.trajectories import Dwell, interpolate, tool_profile, with_cut_feed
from drivers.schema import load_schema
from gateway.config import load_rig
from hilconf.arguments import RUN, add, rig
from hiltools import launch
from hiltools.records import load

from ..cnc import check_path_fits, gcode_offsets
from ..cnc import metrics as contour_metrics
from ..cnc import offsets_setting, voltage_law_argument, windows
from ..gaintables import ensure_milling_gains
from ..registry import Experiment, experiment
from .forces import lateral_force, need_milling_rig, per_rev_max, rev_samples

CORNER_WINDOW_S = 0.5
CONTROLLERS = {"hierarchical": "milling", "decentralized": "milling-decentralized"}

#: Paper II's cases: I-IX hierarchical (q, q_b), X-XIX decentralized (q = 0, q_b).
HIER_CASES = {"I": (1e-3, 5.0), "II": (1e-3, 2.0), "III": (1e-3, 1.0), "IV": (1e-3, 0.5), "V": (1e-3, 1e-2),
              "VI": (1e-3, 5e-3), "VII": (1e-3, 1e-3), "VIII": (2e-3, 1e-3), "IX": (5e-3, 1e-3)}
DEC_CASES = {"X": 10.0, "XI": 8.0, "XII": 5.0, "XIII": 2.0, "XIV": 1.0, "XV": 0.5, "XVI": 0.2, "XVII": 0.1,
             "XVIII": 1e-3, "XIX": 1e-4}


# ------------------------------------------------------------------------------ one run
def force_cap_argument(p) -> None:
    """``--force-cap`` of ``hil run milling`` and ``hil report milling`` (checked by the controller)."""
    p.add_argument("--force-cap", type=float, default=0.0, metavar="N",
                   help="bound the feed so the force model stays below N newtons (default 0: off, as Paper II; "
                        "above --force-ref; docs/paper2.md, the force cap)")


def weights_unit_argument(p) -> None:
    """``--weights-unit`` of ``hil run milling`` and ``hil report milling`` (checked by the
    controller's settings: ``controllers.milling.WEIGHTS_UNITS``)."""
    p.add_argument("--weights-unit", default="mm", metavar="mm|um",
                   help="the position unit q_b weighs the axis errors in (default mm; um: docs/paper2.md)")


@dataclass
class MillingSpec:
    contour: str = "diamond"
    controller: str = "hierarchical"
    q: float | None = None
    q_b: float = 1.0
    r_b: float = 1e3
    force_ref_N: float = 30.0
    size_mm: float = 4.0
    spindle_rpm: float = 7000.0
    depth_mm: float = 0.5
    model: str | None = None            # default: the rig's identified model
    rig: str = "cnc-milling-virtual"
    mode: str = "lockstep"
    overrides: tuple = ()
    record: str | None = None
    spindle_rpm_given: float | None = None      # --spindle as given (None: the program's S, else 7000)
    bus_log: str | None = None
    depth_mm_given: float | None = None         # --depth as given (None: the program's Z, else 0.5)
    weights_unit: str = "mm"                    # the unit q_b weighs the axis errors in (controllers.milling)
    force_cap_N: float = 0.0                    # the controller's force cap (0: off, Paper II; controllers.milling)
    voltage_law: str = "paper"                  # eq. (36) as printed, or the smooth law (controllers.errorspace)

    def controller_name(self) -> str:
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller {self.controller!r} is not allowed; allowed: {', '.join(CONTROLLERS)}")
        return CONTROLLERS[self.controller]

    def controller_settings(self, model: str, offsets: dict | None = None) -> list[str]:
        s = [f'contour="{self.contour}"', f"size_mm={self.size_mm}", f"force_ref_N={self.force_ref_N}",
             f"spindle_rpm={self.spindle_rpm}", f"depth_of_cut_mm={self.depth_mm}", f'model="{model}"',
             f"q_b={self.q_b}", f"r_b={self.r_b}"]
        if self.weights_unit != "mm":
            s.append(f'weights_unit="{self.weights_unit}"')
        if self.force_cap_N:
            s.append(f"force_cap_N={self.force_cap_N}")
        if self.voltage_law != "paper":
            s.append(f'voltage_law="{self.voltage_law}"')
        if offsets:
            s.append(offsets_setting(offsets))
        if self.controller == "hierarchical":
            s.append(f"q={self.q if self.q is not None else 1e-3}")
        return s


def _first_travel_line(path, parts) -> str:
    prog = path.program
    if prog is None or not prog.part_lines:
        return "?"
    return str(prog.part_lines[min(parts)])


def check_toolhead_fits(rig, path, ref, spindle_rpm: float, depth_mm: float) -> None:
    """Refuse a program whose spindle speed or Z leaves the rig's u_spindle or u_z (their dac
    drivers' range times per_V), as the controller would at its start, before anything starts."""
    dacs = rig.drivers.build(load_schema()).dacs
    z, rpm = tool_profile(path, ref, -depth_mm, spindle_rpm)
    for name, values, unit in (("u_spindle", rpm, "rpm"), ("u_z", z, "mm")):
        d = dacs[name]
        toolhead_volts(name, values, 0.0, d.cfg.per_V, unit, d.min_V, d.limit_V, rig.name)


def settings_and_feed(spec: MillingSpec, model_ref: str, offsets: dict | None = None):
    """``spec``'s controller settings (the cap checked) and the feed (mm/s) the supervisory level
    gives its cut (its force model, eq. 18-20): a bad cap or a missing model is refused here,
    before anything starts."""
    settings = parse_settings(MillingSettings, spec.controller_settings(model_ref, offsets))
    check_force_cap(settings)
    return settings, reference_feed_mm_s(settings, load_model(settings))


def reference_feed_of(spec: MillingSpec, rig_name: str | None = None) -> float:
    """The feed (mm/s) of ``spec``'s cut, its model the rig's where ``spec`` names none."""
    if rig_name is None:
        rig_name = load_rig(spec.rig, list(spec.overrides)).name
    return settings_and_feed(spec, spec.model or rig_name)[1]


def run(spec: MillingSpec) -> dict:

    name = spec.controller_name()
    base = load_rig(spec.rig, list(spec.overrides))
    model_ref = spec.model or base.name
    offsets = gcode_offsets(base)
    program_path = load_path(spec.contour, spec.size_mm, 1.0, work_offsets_mm=offsets)   # refused before anything starts
    toolhead = set(TOOLHEAD_OUTPUTS) <= {sp.name for sp in base.drivers.specs if sp.kind == "dac"}
    moving_travel = [i for i in program_path.travel if not isinstance(program_path.parts[i], Dwell)]
    if moving_travel and not toolhead:
        ln = _first_travel_line(program_path, moving_travel)
        raise ValueError(f"{spec.contour}: the program moves with the tool above the part (an x-y move in "
                         f"travel, line {ln}); rig {base.name} has no spindle and Z outputs ({', '.join(TOOLHEAD_OUTPUTS)} "
                         f"on CNC_SPINDLE), so a cut would go on through the travel: use cnc-milling-virtual, run it "
                         f"with hil run contour, or give hil run milling a program that stays in the cut")
    speeds = program_path.program.spindle_speeds() if program_path.program is not None else set()
    if len(speeds) == 1 and spec.spindle_rpm_given is None:
        spec.spindle_rpm = next(iter(speeds))           # the program's M3 S sets the spindle
    depth = program_depth(program_path, 0.0)
    if depth is not None:                               # the program's Z sets the depth
        if spec.depth_mm_given is not None and abs(spec.depth_mm_given - depth) > 1e-9:
            raise ValueError(f"--depth {spec.depth_mm_given:g}: the program cuts {depth:g} mm deep (its Z words)")
        spec.depth_mm = depth
    settings, feed = settings_and_feed(spec, model_ref, offsets)      # a bad cap or no model: refused here
    check_program_spindle(program_path, settings.spindle_rpm)
    path = with_cut_feed(load_path(spec.contour, spec.size_mm, feed, work_offsets_mm=offsets), feed)
    ref = interpolate(path, settings.T, settings.settle_s)
    rig, over = launch.load_private(spec.rig, list(spec.overrides), "milling")
    dyn = need_milling_rig(rig, "hil run milling")
    check_path_fits(rig, ref)
    if toolhead:                                      # the program's spindle and Z within their outputs, before anything starts
        check_toolhead_fits(rig, path, ref, spec.spindle_rpm, spec.depth_mm)
    if launch.is_virtual(rig):                        # the virtual cut is the one the controller expects
        over = over + [f"devices.milling.spindle_rpm={spec.spindle_rpm}", f"devices.milling.depth_of_cut_mm={spec.depth_mm}"]
        if toolhead and program_path.z_mm is not None and program_path.z_mm[0][0] >= 0.0:
            over.append('devices.milling.start="up"')   # a program that starts above the stock: the tool lifted, spindle stopped
    if spec.controller == "hierarchical":
        ensure_milling_gains(settings)
    csets = spec.controller_settings(model_ref, offsets)
    gw_extra = launch.bus_log_args(spec.bus_log)
    m, ctl = launch.recorded_run(
        "milling", spec.record,
        lambda record: launch.run_session(rig, spec.rig, over, spec.mode, record, len(ref) * ref.T, name, csets,
                                          start_devices=launch.is_virtual(rig), gateway_extra=gw_extra),
        lambda record: metrics(record, path, ref, spec.force_ref_N, spec.spindle_rpm, dyn))
    m.update(controller=spec.controller, contour=spec.contour, q=(spec.q if spec.q is not None else 1e-3)
             if spec.controller == "hierarchical" else 0.0, q_b=spec.q_b, r_b=spec.r_b, force_ref_N=spec.force_ref_N,
             reference_feed_mm_s=round(feed, 5), spindle_rpm=spec.spindle_rpm, depth_mm=spec.depth_mm,
             size_mm=spec.size_mm, rig=spec.rig, mode=spec.mode, model=model_ref, record=spec.record,
             bus_log=spec.bus_log, weights_unit=spec.weights_unit, force_cap_N=spec.force_cap_N,
             voltage_law=spec.voltage_law)
    stats = ctl.last_json() or {}
    if spec.force_cap_N:
        m["capped_commands"] = stats.get("capped_commands")
    return m


def metrics(record: str, path, ref, force_ref_N: float, spindle_rpm: float, dyn: str = "forces") -> dict:


    m = contour_metrics(record, path, ref, CORNER_WINDOW_S)
    r = load(record)
    commanded = np.nonzero(np.all(np.isfinite(r["requested"]), axis=1))[0]
    i0 = int(commanded[0]) if len(commanded) else 0
    k = r["k"][i0:] - r["k"][i0]
    lat = lateral_force(r, dyn)[i0:]
    ferr = per_rev_max(lat, rev_samples(spindle_rpm, ref.T)) - force_ref_N
    merr = None
    if "model_force_N" in r["trace_names"]:
        merr = r["trace"][i0:, r["trace_names"].index("model_force_N")] - force_ref_N
    events, steady = windows(ref, k)
    idx = np.clip(k, 0, len(ref.x) - 1)
    cut = ref.cutting[idx] if ref.cutting is not None else np.ones(len(k), bool)
    steady &= cut
    # the force is measured from the first revolution of the cut on: its start (the tool at rest,
    # no chip) is not an error of the controller's; nor is travel (the tool above the part)
    moving = (k * ref.T >= 0.3) & (k < ref.moving_samples) & cut
    # nor a dwell, a pause or a Z move (the tool stands: no chip), nor the 0.3 s after one (it starts again from rest)
    dwells = [i for i, p in enumerate(path.parts) if isinstance(p, Dwell)]
    if dwells:
        held = np.isin(ref.part, dwells)
        ends = np.nonzero(held[:-1] & ~held[1:])[0] + 1
        for e in ends:
            held[e:e + int(round(0.3 / ref.T))] = True
        feeding = ~held[idx]
        moving &= feeding
    else:
        feeding = np.ones(len(k), bool)

    def mx(a, w):
        a = np.abs(a[w]) if a is not None else np.zeros(0)
        return round(float(a.max()), 4) if len(a) else None

    def rms(a, w):
        a = a[w] if a is not None else np.zeros(0)
        return round(float(np.sqrt(np.mean(a * a))), 4) if len(a) else None

    for name, kc in events.items():
        w = (k >= kc) & (k <= kc + CORNER_WINDOW_S / ref.T) & cut
        c = m["corners"].setdefault(name, {})
        c["force_error_N"] = mx(ferr, w)
        c["model_force_error_N"] = mx(merr, w)
    fsteady = steady & feeding
    m["steady_rms"] = {"ex_um": m["steady_rms_um"]["ex"], "ey_um": m["steady_rms_um"]["ey"],
                       "contour_um": m["steady_rms_um"]["contour"], "force_error_N": rms(ferr, fsteady),
                       "model_force_error_N": rms(merr, fsteady)}
    m["steady_mean_force_error_N"] = round(float(ferr[fsteady].mean()), 4) if fsteady.any() else None
    m["max_force_N"] = round(float(lat.max()), 3) if len(lat) else None     # travel included: the tool's load
    m["max_force_error_N"] = mx(ferr, moving)
    m["corner_window_s"] = CORNER_WINDOW_S
    return m


# ------------------------------------------------------------------------------ commands
@experiment
class RunMilling(Experiment):
    """One Paper II run: gateway, virtual milling CNC and controller as three processes; metrics from the record"""

    verb, name = "run", "milling"

    def add_arguments(self, r):
        r.add_argument("--contour", default="diamond", help="diamond or a G-code file (default diamond)")
        r.add_argument("--controller", default="hierarchical", choices=tuple(CONTROLLERS))
        r.add_argument("--q", type=float, default=None, help="force-error weight (default 1e-3; decentralized: 0)")
        r.add_argument("--qb", type=float, default=1.0, help="axial weight q_b (default 1)")
        r.add_argument("--rb", type=float, default=1e3, help="control weight r_b (default 1e3, Paper II)")
        weights_unit_argument(r)
        force_cap_argument(r)
        voltage_law_argument(r, "(36)")
        r.add_argument("--force-ref", type=float, default=30.0, help="max normal force per revolution, N (default 30)")
        r.add_argument("--size", type=float, default=4.0, help="diamond size, mm (default 4)")
        r.add_argument("--spindle", type=float, default=None,
                       help="spindle speed, rpm (default: the program's M3 S, else 7000)")
        r.add_argument("--depth", type=float, default=None, help="depth of cut, mm (default: the program's Z, else 0.5)")
        r.add_argument("--model", default=None, help="force model (.json or a rig name; default the rig's)")
        add(r, rig("cnc-milling-virtual"), RUN)
        r.add_argument("--bus-log", default=None, metavar="FILE",
                       help="the gateway's log of every frame (.log candump -L, .asc, .blf; docs/tools.md)")
        r.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        if args.controller == "decentralized" and args.q not in (None, 0.0):
            print("hil run milling: error: --q: the decentralized controller has q = 0", file=sys.stderr)
            return 2
        launch.show_progress(not args.json, "hil run milling")
        m = run(MillingSpec(args.contour, args.controller, args.q, args.qb, args.rb, args.force_ref, args.size,
                            args.spindle if args.spindle is not None else 7000.0,
                            args.depth if args.depth is not None else 0.5, args.model, args.rig,
                            args.mode, tuple(args.overrides), args.record, args.spindle, args.bus_log, args.depth,
                            args.weights_unit, args.force_cap, args.voltage_law))
        if args.json:
            print(json.dumps(m, indent=2, default=str))
        else:
            print_run(m)
        if m["faults"]:
            print(f"hil run milling: faults latched during the run: {', '.join(m['faults'])}", file=sys.stderr)
            return 1
        return 0


def print_run(m: dict) -> None:
    s = m["steady_rms"]
    print(f"{m['controller']} milling on {m['contour']} (q = {m['q']:g}, q_b = {m['q_b']:g}, r_b = {m['r_b']:g}): "
          f"F_ref {m['force_ref_N']:g} N -> feed {m['reference_feed_mm_s']:.4f} mm/s at {m['spindle_rpm']:g} rpm, "
          f"{m['depth_mm']:g} mm; {m['samples']} samples, {m['realtime_factor']}x real time, faults {m['faults'] or 'none'}")
    for name, c in m["corners"].items():
        print(f"  {name:7s} corner  ex {c['ex']} um, ey {c['ey']} um, contour {c['contour']} um, "
              f"force error {c.get('force_error_N')} N (model {c.get('model_force_error_N')} N)")
    print(f"  steady RMS     ex {s['ex_um']} um, ey {s['ey_um']} um, contour {s['contour_um']} um, "
          f"force error {s['force_error_N']} N (mean {m['steady_mean_force_error_N']} N)")
    print(f"  max lateral force {m['max_force_N']} N")
    if m.get("force_cap_N"):
        print(f"  force cap {m['force_cap_N']:g} N: {m.get('capped_commands')} axis commands bounded")
    if m.get("travel_samples"):
        print(f"  travel (the tool above the stock): {m['travel_samples']} samples, left out of the figures")


def case_spec(case: str, model: str | None = None, **kw) -> MillingSpec:
    """Paper II's case ``case`` (I-XIX) as a run."""
    if case in HIER_CASES:
        q, qb = HIER_CASES[case]
        return MillingSpec(controller="hierarchical", q=q, q_b=qb, model=model, **kw)
    if case in DEC_CASES:
        return MillingSpec(controller="decentralized", q_b=DEC_CASES[case], model=model, **kw)
    raise ValueError(f"case {case!r}: Paper II's cases are {', '.join([*HIER_CASES, *DEC_CASES])}")


def emphasis(case: str) -> float:
    """The x axis of Paper II's Fig. 8: q/q_b (hierarchical) or 1/q_b (decentralized)."""
    if case in HIER_CASES:
        q, qb = HIER_CASES[case]
        return q / qb
    return 1.0 / DEC_CASES[case]


#: The diamond's half angle (controllers.trajectories.diamond): the right corner is two edges from
#: the start, ``size / cos(20 deg)`` of path.
DIAMOND_HALF_ANGLE_DEG = 20.0


def corner_phase_sizes(spec: MillingSpec, phases: int) -> tuple[list[float], float]:
    """Diamond sizes (mm) whose right corner comes ``j / phases`` of a span later (j = 0 ..
    phases - 1), and the span (s): one tooth period where the rig's virtual cut states its flutes
    (the corner's phase against the sample instants and against the flutes both sweep), else one
    sample period. Figures of one run are one draw of that phase: a run a thousandth of a
    millimetre larger turns its corner at another instant (docs/paper2.md, the corner's phase)."""
    if phases < 1:
        raise ValueError(f"--corner-phases {phases}: at least 1")
    rig = load_rig(spec.rig, list(spec.overrides))
    T = rig.sample_period_s
    flutes = rig.data.get("devices", {}).get("milling", {}).get("flutes")
    span = 60.0 / (spec.spindle_rpm * flutes) if flutes else T
    step = span * reference_feed_of(spec, rig.name) * math.cos(math.radians(DIAMOND_HALF_ANGLE_DEG)) / phases
    return [spec.size_mm + j * step for j in range(phases)], span


def phase_summary(m: dict, shift_s: float) -> dict:
    """What a corner-phase run adds to its case: the right corner's figures and the force's."""
    rc = m["corners"]["right"]
    return {"corner_shift_ms": round(shift_s * 1e3, 4), "size_mm": m["size_mm"], "right_force_error_N": rc["force_error_N"],
            "right_ex_um": rc["ex"], "right_ey_um": rc["ey"], "right_contour_um": rc["contour"],
            "max_force_N": m["max_force_N"], "faults": m["faults"]}
