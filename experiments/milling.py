"""Paper II on the milling rig: ``hil identify milling`` (the force model, eq. 18) and
``hil run milling`` (one hierarchical or decentralized run, metrics from the record).

**Identification.** For each (spindle speed, depth of cut) of a grid, one run through the gateway:
x is driven open loop along a straight slot, one constant voltage per feed per tooth
(``f_t = V / (N_s N_f)``, :data:`IDENT_GAIN_MM_S_PER_V`), the virtual dynamometer measures. Per segment, after
``SEGMENT_SKIP_S`` of transient: the measured feed (encoder positions) and ``F_n^max``, the
largest lateral force ``|(f_x, f_y)|`` over each trailing spindle revolution, averaged over the
segment. The dynamometer samples at 1 kHz, a few samples per tooth pass: a revolution's largest
*sample* is below the continuous peak (by ~0.5 % on the Paper II cut, measured on the virtual
model), and the same estimator is used for the model and for the metrics, so what the model
predicts is what the metrics read. Eq. (18) is fitted to all points (:func:`controllers.forcemodel.fit`).
Each run commands its spindle speed and depth of cut over the wire where the rig has the
``CNC_SPINDLE`` outputs (a constant ``u_spindle`` and ``u_z`` column of the playback), and the
virtual rig starts in the cut at them (``--set devices.milling.*``). Identification stays on a
virtual rig: on a machine each run would need its own fresh slot in the stock.

**Metrics** (``hil run milling``), from the record:

- ``ex``, ``ey``, ``contour`` (um): as ``hil run contour`` (:func:`experiments.contour.metrics`),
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
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers.base import parse_settings
from controllers.forcemodel import fit, model_path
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
from controllers.trajectories import Dwell, diamond, interpolate, tool_profile, with_cut_feed
from drivers.machines import need
from drivers.schema import load_schema
from gateway.config import load_rig
from hilconf.arguments import RUN, add, rig
from hiltools import launch
from hiltools.records import load

from .cluster import fan_out
from .contour import check_path_fits, gcode_offsets
from .contour import metrics as contour_metrics
from .contour import offsets_setting, windows
from .gaintables import ensure_milling_gains
from .registry import Experiment, experiment

#: Spindle speeds whose tooth period is not a whole number of samples: at 5000 rpm (4 flutes: 3.000
#: ms) the 1 kHz dynamometer sees only 3 phases of each tooth pass, and the per-revolution maximum
#: reads up to 2.5 % low (measured); 5500 rpm (2.727 ms) sweeps the phases.
IDENT_SPINDLES_RPM = (5500.0, 6500.0, 7000.0, 8000.0)
IDENT_DEPTHS_MM = (0.3, 0.4, 0.5, 0.6)
IDENT_FEEDS_PER_TOOTH_MM = (0.002, 0.004, 0.006, 0.008)
#: The identification runs are open loop (``hil control playback``): one constant voltage per feed,
#: ``(feed + IDENT_FRICTION_MM_S) / IDENT_GAIN_MM_S_PER_V`` (Paper II's nominal x drive), and the feed
#: that results is measured. Closed loop, the error-space law chatters at the Nyquist rate on the
#: encoder's quantisation (its model inverse has a pole at the ZOH zero, z ~ -0.97): ~2-4 V RMS,
#: +-10 % of the feed, +-20 % of the chip load, and the fit would model the chatter.
IDENT_GAIN_MM_S_PER_V = 1.88
IDENT_FRICTION_MM_S = 0.12
SEGMENT_S = 0.45
SEGMENT_SKIP_S = 0.15
CORNER_WINDOW_S = 0.5
CONTROLLERS = {"hierarchical": "milling", "decentralized": "milling-decentralized"}

#: Paper II's cases: I-IX hierarchical (q, q_b), X-XIX decentralized (q = 0, q_b).
HIER_CASES = {"I": (1e-3, 5.0), "II": (1e-3, 2.0), "III": (1e-3, 1.0), "IV": (1e-3, 0.5), "V": (1e-3, 1e-2),
              "VI": (1e-3, 5e-3), "VII": (1e-3, 1e-3), "VIII": (2e-3, 1e-3), "IX": (5e-3, 1e-3)}
DEC_CASES = {"X": 10.0, "XI": 8.0, "XII": 5.0, "XIII": 2.0, "XIV": 1.0, "XV": 0.5, "XVI": 0.2, "XVII": 0.1,
             "XVIII": 1e-3, "XIX": 1e-4}


def rev_samples(spindle_rpm: float, T: float) -> int:
    """Samples that cover one spindle revolution (rounded up)."""
    return max(1, math.ceil(60.0 / (spindle_rpm * T) - 1e-9))


def per_rev_max(f: np.ndarray, w: int) -> np.ndarray:
    """The largest value over the ``w`` samples up to each sample (fewer at the start)."""
    from scipy.ndimage import maximum_filter1d
    if len(f) == 0:
        return f
    # origin shifts the window to end at the sample: [k - w + 1, k]
    return maximum_filter1d(f, size=w, origin=(w - 1) // 2, mode="nearest")


def lateral_force(r: dict, driver: str = "forces") -> np.ndarray:
    names = r["signal_names"]
    fx = r["signals"][:, names.index(f"{driver}_x_N")]
    fy = r["signals"][:, names.index(f"{driver}_y_N")]
    return np.hypot(fx, fy)


def need_milling_rig(rig, what: str) -> str:
    """The rig's dynamometer driver name; refuse a rig without one (before anything moves)."""
    kinds = {s.name: s.kind for s in rig.drivers.specs}
    try:
        need("cnc", kinds, what)
    except ValueError as exc:
        raise ValueError(f"rig {rig.name} ({rig.machine}): {exc}") from None
    dyn = [n for n, k in kinds.items() if k == "dynamometer"]
    if not dyn:
        raise ValueError(f"rig {rig.name} has no dynamometer driver: {what} measures the cutting force "
                         f"(use cnc-milling-virtual or a rig with a [drivers.NAME] kind = \"dynamometer\")")
    if launch.is_virtual(rig) and not rig.data.get("devices", {}).get("milling", {}).get("enabled", False):
        raise ValueError(f"rig {rig.name}: the virtual milling process is off ([devices.milling] enabled = false): "
                         f"nothing is cut; use cnc-milling-virtual or --set devices.milling.enabled=true")
    return dyn[0]


# ------------------------------------------------------------------------------ identification
def identify(rig_arg: str, overrides: list[str], spindles=IDENT_SPINDLES_RPM, depths=IDENT_DEPTHS_MM,
             feeds_per_tooth=IDENT_FEEDS_PER_TOOTH_MM, mode: str = "lockstep", out: str | None = None,
             progress: bool = True, workers: int = 2) -> dict:
    """Eq. (18) identified on ``rig_arg``: one open-loop run per (spindle, depth), ``workers`` at a
    time, each on its own private bus; the model is saved (``out``, or the rig's cache entry) and
    the points, the fit and its errors returned."""

    base = load_rig(rig_arg, overrides)
    rig = base
    dyn = need_milling_rig(rig, "hil identify milling")
    if not launch.is_virtual(rig):
        raise ValueError(f"rig {rig.name} is not virtual: each identification run slots the stock open loop from a "
                         f"start in the cut, which a machine cannot do from here; identify on the virtual twin, or fit "
                         f"points measured on the machine with controllers.forcemodel.fit")
    _check_ident_grid(spindles, depths, feeds_per_tooth)
    outs = [sp.name for sp in rig.drivers.specs if sp.kind == "dac"]       # the gateway's output order
    per_V = {sp.name: sp.config.per_V for sp in rig.drivers.specs if sp.kind == "dac"}
    flutes = int(rig.data.get("devices", {}).get("milling", {}).get("flutes", 4))
    T = rig.sample_period_s
    runs = [(j, N, d) for j, (N, d) in enumerate((N, d) for N in spindles for d in depths)]
    points = []
    with tempfile.TemporaryDirectory(prefix="hil-millid-") as tmp:
        def one(job: tuple) -> list[dict]:
            """One run on its own private bus and endpoints (runs go ``workers`` at a time)."""
            j, N, d = job
            rig_j, over_j = launch.load_private(rig_arg, overrides, f"millid-{j}")
            feeds = [ft * N * flutes / 60.0 for ft in feeds_per_tooth]
            volts = Path(tmp) / f"steps-{j}.csv"
            n_seg = int(round(SEGMENT_S / T))
            seq = _ident_volts(feeds, n_seg, outs, per_V, N, d)
            np.savetxt(volts, seq, delimiter=",")
            record = f"{tmp}/run-{j}.h5"
            ov = over_j + [f"devices.milling.spindle_rpm={N}", f"devices.milling.depth_of_cut_mm={d}"]
            launch.run_session(rig_j, rig_arg, ov, mode, record, len(seq) * T + 0.05, "playback", [f'file="{volts}"'],
                               start_devices=True)
            return _segment_points(load(record), N, d, T, dyn, feeds, feeds_per_tooth, n_seg)

        for pts in fan_out(one, runs, workers, "identify milling", progress):   # in run order: the fit does not depend on timing
            points.extend(pts)
    model = _fit_points(points)
    target = Path(out) if out else model_path(base.name)
    model.save(target)
    return _ident_result(base.name, target, model, points)


def _check_ident_grid(spindles, depths, feeds_per_tooth) -> None:
    """Refuse a grid eq. (18) cannot be fitted to: too few distinct values, or one out of range (rpm, mm, mm)."""
    for what, vals, lo, hi in (("spindle speed", spindles, 100.0, 200_000.0), ("depth of cut", depths, 1e-3, 20.0),
                               ("feed per tooth", feeds_per_tooth, 1e-5, 1.0)):
        if len(set(vals)) < (3 if what != "feed per tooth" else 2):
            raise ValueError(f"{what}: {len(set(vals))} distinct values; eq. (18) needs at least "
                             f"{3 if what != 'feed per tooth' else 2}")
        bad = [v for v in vals if not lo <= v <= hi]
        if bad:
            raise ValueError(f"{what} {bad[0]:g} is outside [{lo:g}, {hi:g}]")


def _ident_volts(feeds: list[float], n_seg: int, outs: list[str], per_V: dict, N: float, d: float) -> np.ndarray:
    """One run's playback (samples x outputs, V): ``n_seg`` samples per feed (mm/s) on x, open loop, and
    the spindle (rpm) and depth (mm) held where the rig has those outputs."""
    seq = np.zeros((n_seg * len(feeds), len(outs)))
    for s, v in enumerate(feeds):          # x only, open loop: the nominal volts for the feed
        seq[s * n_seg:(s + 1) * n_seg, outs.index("u_x")] = (v + IDENT_FRICTION_MM_S) / IDENT_GAIN_MM_S_PER_V
    for name, value in (("u_spindle", N), ("u_z", -d)):     # the spindle and the depth over the wire, where it has them
        if name in outs:
            seq[:, outs.index(name)] = value / per_V[name]
    return seq


def _segment_points(r: dict, N: float, d: float, T: float, dyn: str, feeds: list[float], feeds_per_tooth,
                    n_seg: int) -> list[dict]:
    """One run's record ``r`` as points: per feed segment the measured feed (mm/s, a line through x) and
    the mean and std of the per-revolution largest lateral force (N) after ``SEGMENT_SKIP_S``."""
    faults = sorted({e["kind"] for e in r["events"] if e["latched"]})
    if faults:
        raise RuntimeError(f"identification run at {N:g} rpm, {d:g} mm latched {', '.join(faults)}")
    commanded = np.nonzero(np.all(np.isfinite(r["requested"]), axis=1))[0]
    i0 = int(commanded[0]) if len(commanded) else 0
    k = r["k"][i0:] - r["k"][i0]
    F = per_rev_max(lateral_force(r, dyn)[i0:], rev_samples(N, T))
    x = r["signals"][i0:, r["signal_names"].index("x_mm")]
    pts = []
    for s, v in enumerate(feeds):
        idx = np.nonzero((k >= s * n_seg + int(SEGMENT_SKIP_S / T)) & (k < (s + 1) * n_seg))[0]
        if len(idx) < 20:
            raise RuntimeError(f"segment {s} at {N:g} rpm, {d:g} mm has {len(idx)} steady samples")
        v_meas = float(np.polyfit(k[idx] * T, x[idx], 1)[0])
        pts.append({"spindle_rpm": N, "depth_mm": d, "feed_per_tooth_mm": feeds_per_tooth[s],
                    "target_feed_mm_s": round(v, 6), "measured_feed_mm_s": round(v_meas, 6),
                    "force_N": round(float(F[idx].mean()), 5), "force_std_N": round(float(F[idx].std()), 5)})
    return pts


def _fit_points(points: list[dict]):
    """Eq. (18) fitted to ``points``; each point gets the model's force (N) and its error (%)."""
    P = {k: np.array([p[k] for p in points]) for k in ("measured_feed_mm_s", "spindle_rpm", "depth_mm", "force_N")}
    model = fit(P["measured_feed_mm_s"] * 60.0, P["spindle_rpm"], P["depth_mm"], P["force_N"])
    pred = model.force_N(P["measured_feed_mm_s"] * 60.0, P["spindle_rpm"], P["depth_mm"])
    for p, f in zip(points, pred):
        p["model_N"] = round(float(f), 5)
        p["error_pct"] = round(float(100.0 * (f / p["force_N"] - 1.0)), 4)
    return model


def _ident_result(rig_name: str, target: Path, model, points: list[dict]) -> dict:
    """What ``hil identify milling`` returns: the model's file, fit errors (%), parameters, ranges, the points."""
    res = {"rig": rig_name, "model": target.as_posix(), "rms_pct": round(model.rms_pct, 4),
           "max_abs_error_pct": round(max(abs(p["error_pct"]) for p in points), 4), "points": points,
           "parameters": {k: v for k, v in model.to_json().items() if k in ("K1", "b1", "kc1", "kc2", "kc3", "kd1", "kd2", "kd3")},
           "ranges": {"feed_mm_min": model.feed_mm_min, "spindle_rpm": model.spindle_rpm, "depth_mm": model.depth_mm},
           "paper2_rms_pct": 0.26}
    if 7000.0 >= model.spindle_rpm[0] and 7000.0 <= model.spindle_rpm[1] and model.depth_mm[0] <= 0.5 <= model.depth_mm[1]:
        res["feed_for_30N_at_7000rpm_0.5mm_mm_s"] = round(model.feed_for(30.0, 7000.0, 0.5) / 60.0, 5)
    return res


# ------------------------------------------------------------------------------ one run
def _force_cap_argument(p) -> None:
    """``--force-cap`` of ``hil run milling`` and ``hil report milling`` (checked by the controller)."""
    p.add_argument("--force-cap", type=float, default=0.0, metavar="N",
                   help="bound the feed so the force model stays below N newtons (default 0: off, as Paper II; "
                        "above --force-ref; docs/paper2.md, the force cap)")


def _weights_unit_argument(p) -> None:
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
             bus_log=spec.bus_log, weights_unit=spec.weights_unit, force_cap_N=spec.force_cap_N)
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
        _weights_unit_argument(r)
        _force_cap_argument(r)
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
                            args.weights_unit, args.force_cap))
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


# ------------------------------------------------------------------------------ hil identify milling
def _floats(text: str) -> tuple[float, ...]:
    import argparse
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected numbers separated by commas") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one number")
    return vals


@experiment
class IdentifyMilling(Experiment):
    """Paper II's force model, eq. (18), from open-loop cuts on a virtual milling rig through the gateway"""

    verb, name = "identify", "milling"

    def add_arguments(self, p):
        add(p, rig("cnc-milling-virtual"), RUN[0])
        p.add_argument("--spindles", type=_floats, default=IDENT_SPINDLES_RPM, metavar="RPM,...",
                       help="spindle speeds (default 5500,6500,7000,8000)")
        p.add_argument("--depths", type=_floats, default=IDENT_DEPTHS_MM, metavar="MM,...",
                       help="depths of cut (default 0.3,0.4,0.5,0.6)")
        p.add_argument("--feeds-per-tooth", type=_floats, default=IDENT_FEEDS_PER_TOOTH_MM, metavar="MM,...",
                       help="feeds per tooth (default 0.002,0.004,0.006,0.008)")
        p.add_argument("--out", default=None, metavar="JSON", help="write the model here (default: the rig's, in the cache)")
        p.add_argument("--workers", type=int, default=2, help="runs at a time, each on its own bus (default 2)")
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        try:
            res = identify(args.rig, args.overrides, args.spindles, args.depths, args.feeds_per_tooth, args.mode, args.out,
                           workers=args.workers)
        except RuntimeError as exc:
            print(f"hil identify milling: error: {exc}", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(res, indent=2))
            return 0
        p = res["parameters"]
        print(f"F_n^max = {p['K1']:.5g} V^{p['b1']:.4f} (n^{p['kc1']:.4f} (n^2 {p['kc2']:+.4g} n {p['kc3']:+.4g})) "
              f"(d^{p['kd1']:.4f} (d^2 {p['kd2']:+.4g} d {p['kd3']:+.4g}))  [N; V mm/min, n 1000 rpm, d mm]")
        print(f"  {len(res['points'])} points, RMS error {res['rms_pct']:.3f} % (Paper II: 0.26 %), "
              f"worst {res['max_abs_error_pct']:.3f} %")
        if "feed_for_30N_at_7000rpm_0.5mm_mm_s" in res:
            print(f"  30 N at 7000 rpm, 0.5 mm: feed {res['feed_for_30N_at_7000rpm_0.5mm_mm_s']:.4f} mm/s")
        print(f"  model written to {res['model']}")
        return 0


# ------------------------------------------------------------------------------ the report
FIG4_CASES = ("I", "III", "V", "VI", "IX")
FIG7_CASES = ("X", "XIV", "XVIII", "XIX")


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


def run_cases(out: Path, cases=(*HIER_CASES, *DEC_CASES), model: str | None = None, workers: int = 2,
              progress: bool = True, weights_unit: str = "mm", overrides: tuple = (), corner_phases: int = 1,
              force_cap_N: float = 0.0) -> dict:
    """Every case, ``workers`` at a time (each its own three processes on a private bus; lockstep,
    so the figures do not depend on it); the records are kept in ``out``. ``overrides``: the
    rig's ``--set KEY=VALUE`` for every run (e.g. a finer encoder: docs/paper2.md).
    ``corner_phases`` N > 1: each case N times, its right corner moved over one tooth period
    (:func:`corner_phase_sizes`); the case's figures are the first run's (the diamond as given),
    and ``corner_phases`` lists every run's (only the first run's record is kept)."""
    out.mkdir(parents=True, exist_ok=True)
    cases = list(cases)
    kw = dict(weights_unit=weights_unit, overrides=tuple(overrides), force_cap_N=force_cap_N)
    sizes, span = corner_phase_sizes(case_spec(cases[0], model, **kw), corner_phases) if corner_phases > 1 else ([None], 0.0)
    jobs = [(c, j) for c in cases for j in range(len(sizes))]

    def one(job):
        c, j = job
        extra = {} if sizes[j] is None else {"size_mm": sizes[j]}
        return run(case_spec(c, model, record=str(out / f"case_{c}.h5") if j == 0 else None, **kw, **extra))
    ms = fan_out(one, jobs, workers, "Paper II cases", progress)
    res = {}
    for (c, j), m in zip(jobs, ms):
        if j == 0:
            res[c] = m
        if len(sizes) > 1:
            res[c].setdefault("corner_phases", []).append(phase_summary(m, j * span / len(sizes)))
    return res


def phase_values(m: dict, key: str) -> list[float]:
    """A case's ``key`` (a :func:`phase_summary` name) over its corner phases: an axis error over
    the runs the interlock did not stop (after a stop the axes stand and the reference goes on),
    the force over all of them."""
    return [p[key] for p in m.get("corner_phases") or () if not (key.endswith("_um") and p["faults"])]


def phase_range(m: dict, key: str) -> str:
    """``value`` of the case, with ``[min-max]`` over its corner phases where it has them."""
    v = {"right_force_error_N": m["corners"]["right"]["force_error_N"], "max_force_N": m["max_force_N"],
         "right_ex_um": m["corners"]["right"]["ex"]}[key]
    vals = phase_values(m, key)
    return f"{v} [{min(vals):.1f}-{max(vals):.1f}]" if vals else f"{v}"


def write_report(results: dict, out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")

    files = []
    any_m = next(iter(results.values()))
    ref = interpolate(diamond(any_m["size_mm"], any_m["reference_feed_mm_s"]))
    for fname, group, title in (("right_corner_hierarchical.png", FIG4_CASES, "hierarchical (Fig. 4)"),
                                ("right_corner_decentralized.png", FIG7_CASES, "decentralized (Fig. 7)")):
        p = _right_corner_figure(results, group, title, ref, any_m["force_ref_N"], out / fname)
        if p is not None:
            files.append(p)
    files.append(_fig8_figure(results, out / "fig8_max_errors.png"))
    lines = _report_head(any_m)
    for title, group in (("Table 1: hierarchical (emphasis q/q_b)", HIER_CASES), ("Table 2: decentralized, q = 0 (emphasis 1/q_b)", DEC_CASES)):
        cs = [c for c in group if c in results]
        if cs:
            lines += _case_table(title, cs, results)
    lines += ["Figures: " + ", ".join(f"[{f.name}]({f.name})" for f in files)]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return files + [md]


def _right_corner_figure(results: dict, group, title: str, ref, F_ref: float, p: Path) -> Path | None:
    """Fig. 4 / Fig. 7 at ``p``: the right-corner transients (x-y, e_x, e_y in um, force error in N) of
    ``group``'s cases that ran; None if none did."""
    import matplotlib.pyplot as plt
    kc = ref.corner_k["right"]
    cs = [c for c in group if c in results]
    if not cs:
        return None
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.6))
    for c in cs:
        r = load(results[c]["record"])
        x, y = r["signals"][:, 0], r["signals"][:, 2]
        k = r["k"] - r["k"][0]
        w = (k >= kc - 30) & (k <= kc + 400)
        lab = f"{c} ({'q/q_b' if c in HIER_CASES else '1/q_b'} = {emphasis(c):g})" + (" tripped" if results[c]["faults"] else "")
        F = per_rev_max(lateral_force(r), rev_samples(results[c]["spindle_rpm"], ref.T))
        axes[0].plot((x[w] - ref.x[kc]) * 1e3, (y[w] - ref.y[kc]) * 1e3, lw=1, label=lab)
        axes[1].plot(k[w] - kc, (ref.x[k[w]] - x[w]) * 1e3, lw=1, label=lab)
        axes[2].plot(k[w] - kc, (ref.y[k[w]] - y[w]) * 1e3, lw=1, label=lab)
        axes[3].plot(k[w] - kc, F[w] - F_ref, lw=1, label=lab)
    kk = np.arange(kc - 300, min(len(ref.x), kc + 300))
    axes[0].plot((ref.x[kk] - ref.x[kc]) * 1e3, (ref.y[kk] - ref.y[kc]) * 1e3, "k--", lw=1, label="path")
    axes[0].set_xlim(-150, 60)
    axes[0].set_ylim(-120, 120)
    for a, t in zip(axes, ("x-y near the right corner (um)", "e_x (um) vs samples after the corner",
                           "e_y (um)", f"force error: per-revolution max - {F_ref:g} N")):
        a.set_title(f"{title}: {t}", fontsize=9)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _fig8_figure(results: dict, p: Path) -> Path:
    """Fig. 8 at ``p``: the maximum right-corner errors (um, N) against the emphasis, both controllers."""
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.4))
    for group, label, mk in ((HIER_CASES, "hierarchical (q/q_b)", "o-"), (DEC_CASES, "decentralized (1/q_b)", "s--")):
        cs = [c for c in group if c in results]
        if cs:
            _fig8_group(axes, results, cs, group, label, mk)
    for a, t in zip(axes, ("max e_x (um)", "max e_y (um)", "max contour error (um)", "max force error (N)")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("emphasis on force: q/q_b or 1/q_b")
        a.set_title(f"right corner: {t} (Fig. 8)", fontsize=9)
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _fig8_group(axes, results: dict, cs: list[str], group: dict, label: str, mk: str) -> None:
    """One controller's cases ``cs`` on Fig. 8's four panels: the maxima, their spread over the corner phases, the trips."""
    xs = [emphasis(c) for c in cs]
    for a, key in zip(axes, ("ex", "ey", "contour", "force_error_N")):
        a.plot(xs, [results[c]["corners"]["right"][key] for c in cs], mk, label=label)
        pkey = {"ex": "right_ex_um", "force_error_N": "right_force_error_N"}.get(key)
        if pkey and all(results[c].get("corner_phases") for c in cs):       # the spread over the corner's phase
            vals = [phase_values(results[c], pkey) or [results[c]["corners"]["right"][key]] for c in cs]
            lo, hi = [min(v) for v in vals], [max(v) for v in vals]
            a.fill_between(xs, lo, hi, alpha=0.15, color=a.lines[-1].get_color(),
                           label=f"{label.split()[0]}: range over {len(results[cs[0]]['corner_phases'])} corner phases")
        tripped = [(e, results[c]["corners"]["right"][key]) for c, e in zip(cs, xs) if results[c]["faults"]]
        if tripped:
            a.plot(*zip(*tripped), "rx", ms=10, label="tool-breakage interlock tripped" if group is DEC_CASES else None)


def _report_head(any_m: dict) -> list[str]:
    """``report.md``'s title and the paragraphs on how the cases ran (the cut, the weights, the corner phases)."""
    F_ref = any_m["force_ref_N"]
    lines = ["# Paper II through the gateway: hierarchical force-position control of micro end milling", "",
             f"Diamond {any_m['size_mm']:g} mm, F_ref {F_ref:g} N -> feed {any_m['reference_feed_mm_s']:.4f} mm/s at "
             f"{any_m['spindle_rpm']:g} rpm, {any_m['depth_mm']:g} mm (force model {any_m['model']}); lockstep, three processes, "
             f"R_b = {any_m['r_b']:g} I2, the weights for axis errors in {any_m.get('weights_unit', 'mm')}"
             f"{' (--weights-unit um: docs/paper2.md)' if any_m.get('weights_unit') == 'um' else ''}"
             f"{'; the force cap at ' + format(any_m['force_cap_N'], 'g') + ' N (--force-cap)' if any_m.get('force_cap_N') else ''}. "
             f"Right-corner maxima over {CORNER_WINDOW_S:g} s after the corner; the force is the "
             "dynamometer's largest lateral force over each revolution. Steady figures of a tripped run are after the stop.", ""]
    nph = len(any_m.get("corner_phases") or ())
    if nph:
        lines += [f"Each case was also run with its right corner moved over one tooth period in {nph} steps "
                  f"(--corner-phases {nph}: diamond sizes {any_m['corner_phases'][0]['size_mm']:g}-"
                  f"{any_m['corner_phases'][-1]['size_mm']:.5f} mm); [min-max] over those runs beside the "
                  "first run's figure, and the faults column counts the runs that tripped.", ""]
    return lines


def _case_table(title: str, cs: list[str], results: dict) -> list[str]:
    """Table 1 or 2 as Markdown lines: a row per case of ``cs`` with the figures measured here (um, N)."""
    head = ("| case | q | q_b | emphasis | right ex (um) | right ey (um) | right contour (um) | right force error (N) | "
            "steady ex (um) | steady ey (um) | steady force error (N) | max force (N) | faults |")
    rule = "|" + "---|" * 13
    lines = [f"## {title}", "", head, rule]
    for c in cs:
        m = results[c]
        rc, s = m["corners"]["right"], m["steady_rms"]
        faults = ", ".join(m["faults"]) or "none"
        if m.get("corner_phases"):
            trips = sum(bool(p["faults"]) for p in m["corner_phases"])
            faults = f"{faults}; {trips}/{len(m['corner_phases'])} phases tripped"
        lines.append(f"| {c} | {m['q']:g} | {m['q_b']:g} | {emphasis(c):g} | {phase_range(m, 'right_ex_um')} | {rc['ey']} | "
                     f"{rc['contour']} | {phase_range(m, 'right_force_error_N')} | {s['ex_um']} | {s['ey_um']} | "
                     f"{s['force_error_N']} | {phase_range(m, 'max_force_N')} | {faults} |")
    lines.append("")
    return lines


@experiment
class ReportMilling(Experiment):
    """Paper II's cases I-XIX through the gateway: Fig. 4, 7 and 8 equivalents, Tables 1-2 (PNG + Markdown)"""

    verb, name = "report", "milling"

    def add_arguments(self, p):
        p.add_argument("--out", default="out/report-milling")
        p.add_argument("--cases", default=None, metavar="I,II,...", help="a subset of I-XIX (default all)")
        p.add_argument("--model", default=None, help="force model (.json or a rig name; default cnc-milling-virtual's)")
        p.add_argument("--workers", type=int, default=2, help="runs at a time (default 2)")
        p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="a rig setting for every run (cnc-milling-virtual's), e.g. drivers.x.resolution_mm=1.075e-6")
        p.add_argument("--corner-phases", type=int, default=1, metavar="N",
                       help="run each case N times, its right corner moved over one tooth period (default 1: once)")
        _weights_unit_argument(p)
        _force_cap_argument(p)

    def main(self, args) -> int:
        cases = tuple(c.strip() for c in args.cases.split(",")) if args.cases else (*HIER_CASES, *DEC_CASES)
        bad = [c for c in cases if c not in HIER_CASES and c not in DEC_CASES]
        if bad:
            print(f"hil report milling: error: case {bad[0]!r}; allowed: {', '.join([*HIER_CASES, *DEC_CASES])}", file=sys.stderr)
            return 2
        out = Path(args.out)
        check_force_cap(MillingSettings(force_cap_N=args.force_cap))     # at the cases' 30 N, before any run starts
        if args.overrides:          # a bad key or value is refused before any run starts
            load_rig(MillingSpec.rig, list(args.overrides))
        if not 1 <= args.corner_phases <= 64:
            print(f"hil report milling: error: --corner-phases {args.corner_phases}: allowed 1-64", file=sys.stderr)
            return 2
        res = run_cases(out, cases, args.model, args.workers, weights_unit=args.weights_unit, overrides=tuple(args.overrides),
                        force_cap_N=args.force_cap,
                        corner_phases=args.corner_phases)
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0
