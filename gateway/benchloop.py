"""``hil bench loop`` and ``hil bench lockstep``: the gateway with a virtual rig and a controller,
each its own process, on a private bus.

``loop``: the realtime loop for ``--duration`` s (30 by default) with the PID controller holding
both axes; prints the SYNC wake-up lateness (p50, p99, max, us), the slots skipped after stalls
(``missed``), the commands that missed their deadline, and the samples run.

``lockstep``: ``--duration`` simulated seconds in lockstep with the rig's reference controller
(the CNC: Paper I's hierarchical contour controller; the FEF: Paper III's HMPC); prints
``realtime_factor`` = simulated seconds per wall second (three processes, 2 cores here).

Both print a ``breakdown``: per process (gateway, device node, controller), per sample, what each
measured of itself over its loop (:mod:`hilconf.procstats`: CPU us, user and system apart,
wake-ups = voluntary context switches, preemptions), the system calls per sample where ``perf``
can count them (a window of the run, :func:`_count_syscalls`), and the carrier used.
``--profile DIR`` runs each process under pyinstrument and leaves ``DIR/{gateway,device,controller}
.{txt,html}`` (profiling slows every process: its figures are not the bench's).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import threading
import time

from hilconf.procstats import PROFILE_ENV

from . import launch
from .protocol import GatewayError, request
from .records import summary

#: the reference controller of each machine for ``hil bench lockstep``, with its settings
LOCKSTEP_CONTROLLERS = {
    "cnc": ("hierarchical", lambda d: [f"settle_s={d + 5.0}"]),
    "fef": ("hmpc", lambda d: []),
}
ROLES = ("gateway", "device", "controller")


def _count_syscalls(procs: dict, status_ep: str, window_s: float, out: dict) -> None:
    """System calls per sample of each process, counted by ``perf stat`` (raw_syscalls) over a
    ``window_s`` window once the loop runs; samples in the window from the gateway's status.
    Leaves ``out["syscalls"]`` (per role) or ``out["syscalls_unavailable"]`` (why not)."""
    perf = shutil.which("perf")
    if perf is None:
        out["syscalls_unavailable"] = "perf is not installed"
        return
    try:
        t_end = time.monotonic() + 60.0
        k0 = 0
        while time.monotonic() < t_end:               # wait until the loop is well under way
            try:
                k0 = request(status_ep, {"type": "status"}, 0.5)["status"]["samples"]
            except (GatewayError, KeyError):
                k0 = 0
            if k0 >= 300:
                break
            time.sleep(0.05)
        else:
            out["syscalls_unavailable"] = "the loop did not start within 60 s"
            return
        runs = {}
        for role, p in procs.items():
            runs[role] = subprocess.Popen([perf, "stat", "-x", ",", "-e", "raw_syscalls:sys_enter",
                                           "-p", str(p.popen.pid), "--", "sleep", str(window_s)],
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        k_a = request(status_ep, {"type": "status"}, 2.0)["status"]["samples"]
        t_a = time.monotonic()
        errs = {role: r.communicate(timeout=window_s + 30)[1] for role, r in runs.items()}
        k_b = request(status_ep, {"type": "status"}, 2.0)["status"]["samples"]
        rate = (k_b - k_a) / max(1e-6, time.monotonic() - t_a)      # samples per second
        res = {}
        for role, err in errs.items():
            line = next((ln for ln in err.splitlines() if "raw_syscalls" in ln), "")
            field = line.split(",")[0] if line else ""
            if not field.strip().isdigit():
                out["syscalls_unavailable"] = f"perf could not count ({err.strip().splitlines()[-1:] or ['no output']})"
                return
            res[role] = round(int(field) / max(1.0, rate * window_s), 2)
        out["syscalls"] = res
        out["syscalls_window_s"] = window_s
    except (GatewayError, subprocess.TimeoutExpired, OSError) as exc:
        out["syscalls_unavailable"] = f"{type(exc).__name__}: {exc}"


def _run(rig_arg: str, mode: str, duration: float, controller: str, settings: list[str], extra=None,
         overrides=(), profile: str | None = None, syscall_window_s: float = 0.5) -> tuple[dict, dict, dict]:
    rig, over = launch.load_private(rig_arg, list(overrides), f"bench-{mode}")
    counted: dict = {}
    threads = []

    def during(procs):
        roles = dict(zip(ROLES, [procs[1], procs[0], procs[2]]))      # started: device, gateway, controller
        t = threading.Thread(target=_count_syscalls, args=(roles, rig.gateway.endpoints.status, syscall_window_s, counted),
                             daemon=True)
        t.start()
        threads.append(t)

    keep: dict = {}
    old = os.environ.get(PROFILE_ENV)
    if profile:
        os.environ[PROFILE_ENV] = os.path.abspath(profile)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            rec = f"{tmp}/bench.h5"
            gw, ctl = launch.run_session(rig, rig_arg, over, mode, rec, duration, controller, settings,
                                         gateway_extra=extra, timeout_s=duration * 20 + 60,
                                         during=None if profile else during, keep=keep)
            for t in threads:
                t.join(5)
            res, s = gw.last_json() or {}, summary(rec)
    finally:
        if profile:
            if old is None:
                os.environ.pop(PROFILE_ENV, None)
            else:
                os.environ[PROFILE_ENV] = old
    dev = keep["virtual"].last_json() or {}
    breakdown = {"gateway": res.get("process"), "device": dev.get("process"),
                 "controller": (ctl.last_json() or {}).get("process")}
    for role, n in counted.get("syscalls", {}).items():
        if breakdown.get(role) is not None:
            breakdown[role]["syscalls"] = n
    extra_info = {"carrier": res.get("carrier", rig.transport.describe()), "controller": controller}
    if "syscalls_unavailable" in counted:
        extra_info["syscalls_unavailable"] = counted["syscalls_unavailable"]
    elif not profile:
        extra_info["syscalls_window_s"] = counted.get("syscalls_window_s")
    if profile:
        extra_info["profiles"] = sorted(f"{profile}/{r}.txt" for r in ROLES if os.path.exists(f"{profile}/{r}.txt"))
    return res, s, {"breakdown": breakdown, **extra_info}


def bench_loop(args) -> dict:
    extra = []
    if args.rt_priority is not None:
        extra += ["--rt-priority", str(args.rt_priority)]
    if args.cpu is not None:
        extra += ["--cpu", str(args.cpu)]
    res, s, info = _run(args.rig, "realtime", args.duration, "pid", [], extra, getattr(args, "overrides", []),
                        getattr(args, "profile", None), 2.0)
    t = s["timing"]
    return {
        "p50_late_us": t["p50_late_us"], "p99_late_us": t["p99_late_us"], "max_late_us": round(t["max_late_us"], 1),
        "missed": res.get("timing", {}).get("skipped_slots"), "late_commands": s["missed_commands"],
        "samples_with_late_inputs": s["samples_with_late_inputs"],
        "out_of_step_heartbeats": res.get("timing", {}).get("out_of_step_heartbeats"),
        "samples": s["samples"], "p50_turnaround_us": t["p50_turnaround_us"], "p99_turnaround_us": t["p99_turnaround_us"],
        "duration_s": args.duration, "faults": s["faults_seen"], "realtime_setup": res.get("realtime_setup"),
        "aim_p99_late_us": 50.0, **info,
    }


def bench_lockstep(args) -> dict:
    from .config import load_rig

    machine = load_rig(args.rig, getattr(args, "overrides", [])).machine
    name, sets = LOCKSTEP_CONTROLLERS.get(machine, ("playback", None))
    controller = getattr(args, "controller", None) or name
    if controller == "playback":
        settings = ["signal=steps", "amplitude_V=3.0", f"duration_s={args.duration}", "repeat=true"]
    else:
        settings = sets(args.duration) if controller == name and sets else []
    settings += list(getattr(args, "controller_set", []) or [])
    res, s, info = _run(args.rig, "lockstep", args.duration, controller, settings,
                        overrides=getattr(args, "overrides", []), profile=getattr(args, "profile", None))
    # wall time from the first sample to the last (not the start-up: process launch, join, hello)
    return {"realtime_factor": round(s["duration_s"] / max(1e-9, s["wall_span_s"]), 2), "samples": s["samples"],
            "simulated_s": s["duration_s"], "wall_s": round(s["wall_span_s"], 3), "missed_commands": s["missed_commands"],
            "faults": s["faults_seen"], "aim_realtime_factor": 10.0 if machine == "cnc" else 5.0, **info}
