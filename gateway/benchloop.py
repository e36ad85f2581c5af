"""``hil bench loop`` and ``hil bench lockstep``: the gateway with a virtual rig and a controller,
each its own process, on a private bus.

``loop``: the realtime loop for ``--duration`` s (30 by default) with the PID controller holding
both axes; prints the SYNC wake-up lateness (p50, p99, max, us), the slots skipped after stalls
(``missed``), the commands that missed their deadline, and the samples run.

``lockstep``: ``--duration`` simulated seconds in lockstep with the playback controller; prints
``realtime_factor`` = simulated seconds per wall second (three processes, 2 cores here).
"""
from __future__ import annotations

import tempfile

from . import launch
from .records import summary


def _run(rig_arg: str, mode: str, duration: float, controller: str, settings: list[str], extra=None,
         overrides=()) -> tuple[dict, dict]:
    rig, over = launch.load_private(rig_arg, list(overrides), f"bench-{mode}")
    with tempfile.TemporaryDirectory() as tmp:
        rec = f"{tmp}/bench.h5"
        gw, _ = launch.run_session(rig, rig_arg, over, mode, rec, duration, controller, settings,
                                   gateway_extra=extra, timeout_s=duration * 20 + 60)
        return gw.last_json() or {}, summary(rec)


def bench_loop(args) -> dict:
    extra = []
    if args.rt_priority is not None:
        extra += ["--rt-priority", str(args.rt_priority)]
    if args.cpu is not None:
        extra += ["--cpu", str(args.cpu)]
    res, s = _run(args.rig, "realtime", args.duration, "pid", [], extra, getattr(args, "overrides", []))
    t = s["timing"]
    return {
        "p50_late_us": t["p50_late_us"], "p99_late_us": t["p99_late_us"], "max_late_us": round(t["max_late_us"], 1),
        "missed": res.get("timing", {}).get("skipped_slots"), "late_commands": s["missed_commands"],
        "samples_with_late_inputs": s["samples_with_late_inputs"],
        "out_of_step_heartbeats": res.get("timing", {}).get("out_of_step_heartbeats"),
        "samples": s["samples"], "p50_turnaround_us": t["p50_turnaround_us"], "p99_turnaround_us": t["p99_turnaround_us"],
        "duration_s": args.duration, "faults": s["faults_seen"], "realtime_setup": res.get("realtime_setup"),
        "aim_p99_late_us": 50.0,
    }


def bench_lockstep(args) -> dict:
    res, s = _run(args.rig, "lockstep", args.duration, "playback",
                  ["signal=steps", "amplitude_V=3.0", f"duration_s={args.duration}", "repeat=true"],
                  overrides=getattr(args, "overrides", []))
    # wall time from the first sample to the last (not the start-up: process launch, join, hello)
    return {"realtime_factor": round(s["duration_s"] / max(1e-9, s["wall_span_s"]), 2), "samples": s["samples"],
            "simulated_s": s["duration_s"], "wall_s": round(s["wall_span_s"], 3), "missed_commands": s["missed_commands"],
            "faults": s["faults_seen"], "aim_realtime_factor": 10.0}
