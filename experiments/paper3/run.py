"""``hil run dashline``: Paper III's dash-line runs through the gateway, figures from the record.

The virtual FEF, the gateway and the controller (``hmpc`` or ``hgtc``) run as three processes; the
gateway starts the PMAC program at the controller's first command (``PMAC_START``), the controller
finishes when the program reports DONE, and the figures come from the record alone: the force
and the PMAC's signals from the gateway's drivers, the line's width from the rig's line-profile
sensor (``LINE_PROFILE``, virtual only; docs/paper3-gateway.md).

**Process data per paste** (what Paper III measured per paste and nozzle before printing, section
5: not controller tuning; the paste starts primed, at its stop force): the force at the program's ram speed (``extrusion_force_N``: 190 N
Gypsum, 585 N Alumina 60 %), the force below which it stops flowing less one load-cell resolution
(``stop_force_N``), and the dwell (70 ms Gypsum, 200 ms Alumina). On a virtual rig they come from the
paste preset's bulk-velocity line; on a real rig give them with ``--set extrusion_force_N=...``.

**Per dash** (the i-th extrude-on in the record is dash i):

- ``thickness_mm``: mean, std, min, max of the line sensor's width over the dash's window: its
  nominal extent (``dash_length_mm`` from where the table stood at extrude on, whether paste came
  or not) less ``TRIM_MM`` at each end (the dwell's blob at the start, the ramp-down at the end);
  where the sensor sees no line the width is 0;
- ``force_overshoot_N``: the largest force over ``F_ref`` while extruding (negative: it stayed below);
- ``time_to_force_s``: extrude on -> the force first within one resolution (7 N) of ``F_ref``;
- ``start_delay_s``: extrude on -> the line is from then on at least 90 % of the dash's mean width
  (the last thinner point of the dash's first half, its position taken back to time through the
  dwell and the feed; the dwell alone when none is thinner);
- ``stop_delay_s``: extrude off -> the force within one resolution of the paste's zero-flow force
  (the flow has all but stopped: 0.6 um/s of Gypsum's 10 um/s);
- ``bubble_recovery_s`` (where a bubble released: a force drop of more than ``BUBBLE_DROP_N``
  within ``BUBBLE_WITHIN_S``, to as far below ``F_ref``, while extruding): the release -> the force back within
  7 N of ``F_ref``.
"""
from __future__ import annotations

import json
import sys
from dataclasses import dataclass

import numpy as np

from controllers.base import ControllerError, parse_settings
from controllers.dashline import Hmpc
from controllers.empc import EmpcArtifactError, artifact_path
from hiltools import launch
from hiltools.records import load

from .empc import build
from .. import smoothness
from ..registry import Experiment, experiment

CONTROLLERS = ("hmpc", "hgtc")
TRIM_MM = 2.0
RESOLUTION_N = 7.0
#: the ringing after a switch to velocity emphasis (issue 29): the command against its own 20 ms
#: moving mean, from 50 ms after the switch to the next switch (at most 0.5 s), V
RING_MEAN_S, RING_FROM_S, RING_UNTIL_S = 0.02, 0.05, 0.5
#: at rest: from this long after the stop, until the next start (s)
REST_AFTER_S = 0.2
BUBBLE_DROP_N = 40.0
BUBBLE_WITHIN_S = 0.002
#: Paper III's dwell per run paste (s); other presets get the rig's.
DWELL_S = {"gypsum-run": 0.07, "alumina60-run": 0.2}
_RIG_TABLES = ("devices.", "gateway.", "safety.", "drivers.", "transport.", "rig.")


class _Program:
    """The dash program's numbers the figures need (``hil virtual show``'s ``pmac``)."""

    def __init__(self, dash_length_mm: float, feed_mm_s: float, dwell_s: float, ram_velocity_mm_s: float, **_):
        self.dash_length_mm, self.feed_mm_s, self.dwell_s = dash_length_mm, feed_mm_s, dwell_s
        self.ram_velocity_mm_s = ram_velocity_mm_s


@dataclass
class DashSpec:
    paste: str | None = "gypsum-run"
    controller: str = "hmpc"
    dashes: int | None = None
    rig: str = "fef-virtual"
    sets: tuple = ()
    mode: str = "lockstep"
    record: str | None = None
    bus_log: str | None = None


def process_data(preset: dict, ram_mm_s: float) -> dict:
    """The paste's extrusion force at the ram speed and its stop force, from its bulk-velocity line
    (``preset``: ``hil virtual show``'s ``paste_preset``)."""
    slope, offset = preset["slope_um_s_per_N"], preset["offset_um_s"]
    zero_flow = -offset / slope
    return {"extrusion_force_N": round((ram_mm_s * 1e3 - offset) / slope, 1), "zero_flow_force_N": round(zero_flow, 1),
            "stop_force_N": round(zero_flow - RESOLUTION_N, 1)}


def virtual_devices(rig_arg: str, over: list[str]) -> dict:
    """The rig's virtual devices, resolved (``hil virtual show``: experiments never import
    ``virtual_hw``); a bad value is a ValueError with the device's own message."""
    import subprocess
    cmd = [sys.executable, "-m", "virtual_hw", "show", "--rig", rig_arg]
    for o in over:
        cmd += ["--set", o]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise ValueError((r.stderr.strip().splitlines() or ["hil virtual show failed"])[-1].removeprefix("hil virtual: error: "))
    return json.loads(r.stdout)


def split_sets(sets) -> tuple[list, list]:
    rig = [s for s in sets if s.startswith(_RIG_TABLES)]
    return rig, [s for s in sets if not s.startswith(_RIG_TABLES)]


def run(spec: DashSpec) -> dict:
    if spec.controller not in CONTROLLERS:
        raise ValueError(f"controller {spec.controller!r} is not allowed; allowed: {', '.join(CONTROLLERS)}")
    gw_extra = ["--stop-on-bye", *launch.bus_log_args(spec.bus_log)]
    rig_sets, ctl_sets = split_sets(spec.sets)
    over = list(rig_sets)
    if spec.paste is not None:
        over.insert(0, f'devices.fef.paste="{spec.paste}"')
        if spec.paste in DWELL_S and not any(s.startswith("devices.pmac.dwell_s") for s in rig_sets):
            over.insert(1, f"devices.pmac.dwell_s={DWELL_S[spec.paste]}")
    if spec.dashes is not None:
        over.append(f"devices.pmac.dashes={spec.dashes}")
    rig, over = launch.load_private(spec.rig, over, "dashline")
    kinds = {s.name: s.kind for s in rig.drivers.specs}
    missing = [f"{n} ({k})" for n, k in (("pmac", "pmac_feed"), ("pmac_start", "pmac_start"), ("line", "line_profile"))
               if kinds.get(n) != k]
    if rig.machine != "fef" or missing:
        raise ValueError(f"a dash-line run needs an FEF rig with the PMAC's I/O, its start and the line sensor; rig "
                         f"{rig.name} ({rig.machine}) lacks {', '.join(missing) or 'the FEF machine'}")
    if not launch.is_virtual(rig):
        raise ValueError("a dash-line run starts the virtual FEF; on a real rig start the gateway and "
                         "`hil control hmpc|hgtc` yourself (the PMAC program starts at the controller's first command)")
    dev = virtual_devices(spec.rig, over)
    prog = _Program(**dev["pmac"])
    data = process_data(dev["paste_preset"], prog.ram_velocity_mm_s)
    if not any(s.startswith("devices.fef.initial_force_N") for s in rig_sets):
        # primed, as Paper III's runs were (its force measurement extrudes until the force
        # settles): the paste starts at its stop force, not relaxed at the plunger friction
        over.append(f"devices.fef.initial_force_N={data['stop_force_N']}")
    given = {s.split("=", 1)[0] for s in ctl_sets}
    settings = [f"{k}={data[k]}" for k in ("extrusion_force_N", "stop_force_N") if k not in given] + ctl_sets
    F_ref = float(dict(s.split("=", 1) for s in settings)["extrusion_force_N"])
    if spec.controller == "hmpc":
        _ensure_empc(settings)
    m, ctl = launch.recorded_run(
        "dashline", spec.record,
        lambda record: launch.run_session(rig, spec.rig, over, spec.mode, record, dev["pmac_duration_s"] + 3.0,
                                          spec.controller, settings, start_devices=True,
                                          gateway_extra=gw_extra),
        lambda record: metrics(record, F_ref, data["zero_flow_force_N"], prog))
    m.update(controller=spec.controller, paste=dev["fef"]["paste"], rig=spec.rig, mode=spec.mode, process=data,
             dash_length_mm=prog.dash_length_mm, dwell_s=prog.dwell_s, feed_mm_s=prog.feed_mm_s,
             controller_settings=settings, controller_stats=ctl.last_json(),
             record=spec.record, bus_log=spec.bus_log)
    return m


def _ensure_empc(settings: list[str]) -> None:
    """The HMPC's explicit MPC artifact, built first (with progress) when it is missing, as
    ``hil run contour`` builds its gain table: the same build ``hil build empc`` does."""
    s = parse_settings(Hmpc.Settings, settings)
    spec = s.empc_spec()
    if not artifact_path(spec).is_file():
        print(f"hil run dashline: building the explicit MPC first ({spec.command()}; minutes)", file=sys.stderr)
        build(spec)
    Hmpc(s)                                      # the artifact is readable and is the one for s


def _edges(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.diff(b.astype(np.int8))
    on = np.flatnonzero(d == 1) + 1
    off = np.flatnonzero(d == -1) + 1
    if len(off) < len(on):
        off = np.append(off, len(b))
    return on, off


def _first(mask: np.ndarray) -> int | None:
    i = int(np.argmax(mask)) if len(mask) else 0
    return i if len(mask) and mask[i] else None


def metrics(record: str, F_ref: float, zero_flow_N: float, prog) -> dict:
    r = load(record)
    names = r["signal_names"]
    col = {n: r["signals"][:, names.index(n)] for n in names}
    T = float(json.loads(r["attrs"]["rig"])["rig"]["sample_period_s"]) if "rig" in r["attrs"] else 1e-3
    F, ext = col["force_N"], col["pmac_extrude"] > 0.5
    sensor = col["line_width_mm"], col["line_s_mm"], col["line_dash"], col["line_valid"] > 0.5
    on, off = _edges(ext)
    dashes = [_dash(i, a, b, on, r["t_s"], F, sensor, F_ref, zero_flow_N, T, prog) for i, (a, b) in enumerate(zip(on, off))]
    summary = _summary(dashes)
    wall = r["wall_s"]
    timing = _timing(r)
    return {"dashes": dashes, "summary": summary, "F_ref_N": F_ref, "samples": int(len(r["k"])), "timing": timing,
            "smoothness": _command(r, ext, on, off, dashes, T),
            "faults": sorted({e["kind"] for e in r["events"] if e["latched"]}),
            "realtime_factor": round(float(r["t_s"][-1] - r["t_s"][0]) / max(1e-9, float(wall[-1] - wall[0])), 2)}


def _command(r: dict, ext: np.ndarray, on: np.ndarray, off: np.ndarray, dashes: list[dict], T: float) -> dict:
    """The ram command's smoothness (:mod:`experiments.smoothness`) over the whole run, while
    extruding once the force is reached, and at rest (``REST_AFTER_S`` after a stop to the next
    start); and ``velocity_switch_ringing_V``: the largest distance of the command from its 20 ms
    moving mean from 50 ms after each switch to velocity emphasis (the controller's ``force_mode``
    trace 1 -> 0) to the next switch, at most 0.5 s (None without that trace)."""
    u = r["applied"][:, 0]
    n = len(u)
    extruding = np.zeros(n, bool)
    for a, b, d in zip(on, off, dashes):
        if d["time_to_force_s"] is not None:           # a dash that never reached its force has no steady part
            extruding[int(a) + int(round(d["time_to_force_s"] / T)):int(b)] = True
    rest = ~ext
    for b in off:
        rest[int(b):int(b) + int(round(REST_AFTER_S / T))] = False
    out = {"u_ram": {"run": smoothness.one(u, np.ones(n, bool), T), "extruding": smoothness.one(u, extruding, T),
                     "rest": smoothness.one(u, rest, T)}}
    names = r["trace_names"]
    ring = None
    if "force_mode" in names and n:
        mode = r["trace"][:, names.index("force_mode")]
        sw = np.flatnonzero((mode[:-1] > 0.5) & (mode[1:] < 0.5)) + 1
        m = max(1, int(round(RING_MEAN_S / T)))
        mean = np.convolve(np.nan_to_num(u), np.ones(m) / m, mode="same")
        nxt = np.flatnonzero(np.diff((mode > 0.5).astype(np.int8)) != 0) + 1
        for s0 in sw:
            later = nxt[nxt > s0]
            end = min(int(later[0]) if len(later) else n, s0 + int(round(RING_UNTIL_S / T)), n)
            a = s0 + int(round(RING_FROM_S / T))
            if end > a:
                dev = float(np.nanmax(np.abs(u[a:end] - mean[a:end])))
                ring = dev if ring is None else max(ring, dev)
    out["velocity_switch_ringing_V"] = None if ring is None else round(ring, 4)
    out["velocity_switches"] = int(len(sw)) if "force_mode" in names and n else None
    return out


def _dash(i: int, a: int, b: int, on: np.ndarray, t_s: np.ndarray, F: np.ndarray, sensor: tuple, F_ref: float,
          zero_flow_N: float, T: float, prog) -> dict:
    """Dash ``i`` (extruding over samples ``a:b``): its force figures (N, s), thickness (mm) and bubble (s)."""
    width, s_line, dash_no, valid = sensor
    Fd = F[a:b]
    reach = _first(np.abs(Fd - F_ref) <= RESOLUTION_N)
    after = F[b:on[i + 1] if i + 1 < len(on) else len(F)]
    stop = _first(after <= zero_flow_N + RESOLUTION_N)
    # the sensor over this dash's stretch of path (its number modulo 8 on the wire)
    mine = (dash_no == (i & 7)) & (t_s >= t_s[a])
    if i + 8 < len(on):
        mine &= t_s < t_s[on[i + 8]]
    seen = valid & mine
    d = {"dash": i, "t_on_s": round(float(t_s[a]), 3), "force_overshoot_N": round(float(Fd.max() - F_ref), 1),
         "time_to_force_s": None if reach is None else round(reach * T, 3),
         "stop_delay_s": None if stop is None else round(stop * T, 3)}
    if seen.any():
        _thickness(d, s_line[mine], width[mine], prog)
    _bubble(d, Fd, reach, a, t_s, F_ref, T)
    return d


def _thickness(d: dict, rel: np.ndarray, w: np.ndarray, prog) -> None:
    """A dash's ``thickness_mm`` (mean, std, min, max over its trimmed window) and ``start_delay_s`` into ``d``,
    from the sensor's width ``w`` (mm) at ``rel`` (mm from where the dash starts)."""
    win = (rel >= TRIM_MM) & (rel <= prog.dash_length_mm - TRIM_MM)
    ww = w[win]
    if len(ww):
        mean = float(ww.mean())
        d["thickness_mm"] = {"mean": round(mean, 4), "std": round(float(ww.std()), 4),
                             "min": round(float(ww.min()), 4), "max": round(float(ww.max()), 4)}
        thin = np.flatnonzero((w < 0.9 * mean) & (rel < prog.dash_length_mm / 2))
        # past the dwell's blob, the last point of the first half thinner than 90 % of the mean
        d["start_delay_s"] = round(prog.dwell_s + (float(rel[thin[-1]]) / prog.feed_mm_s if len(thin) else 0.0), 3)


def _bubble(d: dict, Fd: np.ndarray, reach: int | None, a: int, t_s: np.ndarray, F_ref: float, T: float) -> None:
    """A dash's first bubble after it reached the force, where one released: ``bubble_at_s`` and
    ``bubble_recovery_s`` (s) into ``d``."""
    n = max(1, round(BUBBLE_WITHIN_S / T))
    # a bubble: the force falls by more than BUBBLE_DROP_N within 2 ms (a release is a step), to
    # below F_ref by as much (not the way down from an overshoot, nor a force loop's oscillation)
    drops = (np.flatnonzero((Fd[:-n] - Fd[n:] > BUBBLE_DROP_N) & (Fd[n:] < F_ref - BUBBLE_DROP_N))
             if len(Fd) > n else np.zeros(0, int))
    if reach is not None:
        drops = drops[drops > reach]
    if len(drops):
        k = int(drops[0]) + n
        back = _first(np.abs(Fd[k:] - F_ref) <= RESOLUTION_N)
        d["bubble_at_s"] = round(float(t_s[a + k]), 3)
        d["bubble_recovery_s"] = None if back is None else round(back * T, 3)


def _worst(dashes: list[dict], key: str, fn=max):
    """``fn`` (the largest, by default) of ``key`` over the dashes that have it; None if none has."""
    v = [d[key] for d in dashes if d.get(key) is not None]
    return fn(v) if v else None


def _summary(dashes: list[dict]) -> dict:
    """The run's worst figures over its dashes (N, s) and the spread of their thickness (mm)."""
    th = [d["thickness_mm"] for d in dashes if "thickness_mm" in d]
    return {"dashes": len(dashes), "force_overshoot_N": _worst(dashes, "force_overshoot_N"),
            "time_to_force_s": _worst(dashes, "time_to_force_s"), "start_delay_s": _worst(dashes, "start_delay_s"),
            "stop_delay_s": _worst(dashes, "stop_delay_s"), "bubble_recovery_s": _worst(dashes, "bubble_recovery_s"),
            "thickness_mm": None if not th else {
                "mean_min": min(t["mean"] for t in th), "mean_max": max(t["mean"] for t in th),
                "min": min(t["min"] for t in th), "max": max(t["max"] for t in th),
                "spread": round(max(t["max"] for t in th) - min(t["min"] for t in th), 4)}}


def _timing(r: dict) -> dict:
    """The record's turnaround percentiles (us), missed commands and skipped slots."""
    turn = r["turnaround_us"][np.isfinite(r["turnaround_us"])]
    return {"turnaround_p50_us": round(float(np.percentile(turn, 50)), 1) if len(turn) else None,
            "turnaround_p99_us": round(float(np.percentile(turn, 99)), 1) if len(turn) else None,
            "missed_commands": int(r["missed"].sum()), "skipped_slots": int(np.sum(r["overrun"]))}


@experiment
class RunDashline(Experiment):
    """Paper III's dash lines: virtual FEF, gateway and hmpc/hgtc as three processes; figures from the record"""

    verb, name = "run", "dashline"

    def add_arguments(self, r):
        r.add_argument("--paste", default="gypsum-run", help="the virtual paste preset (hil virtual pastes)")
        r.add_argument("--controller", default="hmpc", choices=CONTROLLERS)
        r.add_argument("--dashes", type=int, default=None, help="dashes (default: the rig's devices.pmac.dashes)")
        r.add_argument("--rig", default="fef-virtual")
        r.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                       help="a rig value (devices.*, gateway.*, safety.*, ...) or a controller setting")
        r.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
        r.add_argument("--record", default=None, help="keep the record here")
        r.add_argument("--bus-log", default=None, metavar="FILE",
                       help="the gateway's log of every frame (.log candump -L, .asc, .blf; docs/tools.md)")
        r.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        launch.show_progress(not args.json, "hil run dashline")
        try:
            m = run(DashSpec(args.paste, args.controller, args.dashes, args.rig, tuple(args.sets), args.mode, args.record,
                             args.bus_log))
        except (ValueError, ControllerError, EmpcArtifactError) as exc:
            print(f"hil run dashline: error: {exc}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(m, indent=2, default=str))
        else:
            s = m["summary"]
            print(f"{m['controller']} on {m['paste']} (F_ref {m['F_ref_N']} N): {s['dashes']} dashes, {m['samples']} samples, "
                  f"{m['realtime_factor']}x real time, faults {m['faults'] or 'none'}")
            for d in m["dashes"]:
                t = d.get("thickness_mm", {})
                print(f"  dash {d['dash']}: thickness {t.get('mean')} mm (min {t.get('min')}, max {t.get('max')}), overshoot "
                      f"{d['force_overshoot_N']} N, to force {d['time_to_force_s']} s, start {d.get('start_delay_s')} s, "
                      f"stop {d['stop_delay_s']} s" + (f", bubble recovered in {d['bubble_recovery_s']} s" if "bubble_at_s" in d else ""))
        if m["faults"]:
            print(f"hil run dashline: faults latched during the run: {', '.join(m['faults'])}", file=sys.stderr)
            return 1
        return 0
