"""``hil bench loop`` and ``hil bench lockstep``: the gateway with a virtual rig and a controller,
each its own process, on a private bus.

``loop``: the realtime loop for ``--duration`` s (30 by default) with the PID controller holding
both axes; prints the SYNC wake-up lateness (p50, p99, max, us), the slots skipped after stalls
(``missed``), the commands that missed their deadline, and the samples run.

``lockstep``: ``--duration`` simulated seconds in lockstep with the rig's reference controller
(the CNC: Paper I's hierarchical contour controller; the FEF: Paper III's HMPC, whose run ends
with the PMAC program, ~6 s); prints ``realtime_factor`` = simulated seconds per wall second
(three processes, 2 cores here).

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

from gateway.config import load_rig
from hilconf.procstats import PROFILE_ENV
from hillink.protocol import GatewayError, request, wait_status

from . import launch
from .records import summary

#: the reference controller of each machine for ``hil bench lockstep``, with its settings
LOCKSTEP_CONTROLLERS = {
    "cnc": ("hierarchical", lambda d: [f"settle_s={d + 5.0}"]),
    "fef": ("hmpc", lambda d: []),
}
ROLES = ("gateway", "device", "controller")


_STALL_SCRIPT = r"""
import signal, sys, time
period, limit, end = float(sys.argv[1]), float(sys.argv[2]), time.monotonic() + float(sys.argv[3])
ns, sleep, out, stop = time.monotonic_ns, time.sleep, [], []
signal.signal(signal.SIGUSR1, lambda *a: stop.append(1))
prev = ns()
while not stop:
    sleep(period)
    now = ns()
    if (now - prev) / 1e9 > period + limit:
        out.append((prev, now - prev))
    prev = now
    if now / 1e9 > end:
        break
print(len(out))
for t, g in out:
    print(t, g)
"""


class StallMonitor:
    """One process per CPU (pinned to it) that sleeps ``period_s`` again and again and notes every
    wake-up later than ``limit_s`` beyond it: the stalls of this machine (a vCPU descheduled by
    the host, an interrupt storm) seen from outside the loop, on the CPU they hit (one monitor
    for the whole machine missed a stall of the gateway's CPU while it ran on the other).
    :meth:`stop_now` returns them as (start monotonic s, length s, cpu)."""

    def __init__(self, duration_s: float, period_s: float = 0.0005, limit_s: float = 0.0004, cpus=None):
        import sys
        if cpus is None:
            try:
                cpus = sorted(os.sched_getaffinity(0))
            except (AttributeError, OSError):
                cpus = [None]
        self.procs = []
        for cpu in cpus:
            p = subprocess.Popen([sys.executable, "-c", _STALL_SCRIPT, str(period_s), str(limit_s), str(duration_s)],
                                 stdout=subprocess.PIPE, text=True)
            if cpu is not None:
                try:
                    os.sched_setaffinity(p.pid, {cpu})
                except OSError:
                    cpu = None
            self.procs.append((cpu, p))

    def stop_now(self, timeout_s: float = 10.0) -> list[tuple[float, float, int | None]]:
        """End the watch (SIGUSR1) and return what it saw: (start monotonic s, length s, cpu) each."""
        import signal
        seen = []
        for cpu, p in self.procs:
            p.send_signal(signal.SIGUSR1)
        for cpu, p in self.procs:
            try:
                out, _ = p.communicate(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                continue
            lines = out.split("\n")[1:]
            seen += [(int(a) / 1e9, int(b) / 1e9, cpu) for a, b in (ln.split() for ln in lines if ln.strip())]
        return sorted(seen)

    def kill(self) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait(5)


def _timing(rec: str) -> dict:
    """What the attributions read of a realtime record: its wall origin (monotonic s, None in an
    older record), and per row k, the skipped slots, the missed command, the wall time (s) and
    the controller-connected events' samples."""
    import h5py
    with h5py.File(rec, "r") as f:
        ev = f["events"][:] if "events" in f else []
        origin = f.attrs.get("wall_origin_monotonic_s")
        return {"origin": None if origin is None else float(origin), "k": f["samples/k"][:],
                "missed": f["samples/missed"][:], "skip": f["timing/overrun"][:], "wall": f["timing/wall_s"][:],
                "connected": [int(e["k"]) for e in ev if e["kind"].decode() == "controller" and b"connected" in e["detail"]]}


def _in_a_stall(t: float, stalls: list, margin_s: float, after_s: float = 0.0) -> bool:
    """``t`` (monotonic s) in a stall a monitor saw, within ``margin_s`` of it (and ``after_s`` more
    after its end)."""
    return any(t0 - margin_s <= t <= t0 + g + margin_s + after_s for t0, g, *_ in stalls)


def attribute_skips(rec: str, stalls: list, margin_s: float = 0.002) -> dict:
    """Which of a realtime record's skipped slots fall in (or within ``margin_s`` of) a stall a
    monitor saw (on any CPU: a monitor delayed on the gateway's CPU is the same host stall the
    gateway's late slot is); those before the controller connected (its process starting beside the loop: CPU
    contention, not a stall) are counted apart: ``{"skips", "before_the_controller_connected",
    "attributed", "unattributed", "unattributed_at_k"}``."""
    import numpy as np
    r = _timing(rec)
    k, skip, wall, origin = r["k"], r["skip"], r["wall"], r["origin"]
    k_ctl = r["connected"][0] if r["connected"] else None
    rows = np.nonzero(skip > 0)[0]
    if origin is None:
        return {"skips": int(skip.sum()), "attributed": None, "why": "the record has no wall origin"}
    attributed, left, before = 0, [], 0
    for i in rows:
        if k_ctl is not None and k[i] <= k_ctl:
            before += int(skip[i])              # the controller process was still starting beside the loop
            continue
        # the slot was skipped because the loop was late: the stall ended by this row's wake-up
        if _in_a_stall(origin + float(wall[i]), stalls, margin_s, 0.001 * int(skip[i])):
            attributed += int(skip[i])
        else:
            left.append(int(k[i]))
    return {"skips": int(skip.sum()), "before_the_controller_connected": before, "controller_connected_at_k": k_ctl,
            "attributed": attributed, "unattributed": int(skip.sum()) - before - attributed, "unattributed_at_k": left[:20]}


def attribute_late_commands(rec: str, stalls: list, margin_s: float = 0.002) -> dict:
    """Which of a realtime record's late commands (the previous one held) came in a sample that
    ended in (or within ``margin_s`` of) a stall a monitor saw, or in the sample right after a
    skipped slot (the controller was answering the sample before the jump): ``{"late",
    "in_stalls", "after_a_skip", "neither", "neither_at_k"}``."""
    import numpy as np
    r = _timing(rec)
    k, skip, wall, origin = r["k"], r["skip"], r["wall"], r["origin"]
    rows = np.nonzero(r["missed"] > 0)[0]
    if origin is None:
        return {"late": int(len(rows)), "in_stalls": None, "why": "the record has no wall origin"}
    in_stalls, after_skip, left = 0, 0, []
    for i in rows:
        if _in_a_stall(origin + float(wall[i]), stalls, margin_s):
            in_stalls += 1
        elif skip[i] > 0 or (i > 0 and skip[i - 1] > 0):
            after_skip += 1
        else:
            left.append(int(k[i]))
    return {"late": int(len(rows)), "in_stalls": in_stalls, "after_a_skip": after_skip, "neither": len(left),
            "neither_at_k": left[:20]}


def _count_syscalls(procs: dict, status_ep: str, window_s: float, out: dict) -> None:
    """System calls per sample of each process, counted by ``perf stat`` (raw_syscalls) over a
    ``window_s`` window once the loop runs; samples in the window from the gateway's status.
    Leaves ``out["syscalls"]`` (per role) or ``out["syscalls_unavailable"]`` (why not)."""
    perf = shutil.which("perf")
    if perf is None:
        out["syscalls_unavailable"] = "perf is not installed"
        return
    try:
        _, started = wait_status(status_ep, lambda st: st["samples"] >= 300, 60.0, 0.05, 0.5)   # well under way
        if not started:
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
         overrides=(), profile: str | None = None, syscall_window_s: float = 0.5,
         pin: bool | None = None, post=None, attach=None) -> tuple[dict, dict, dict]:
    """``pin``: :func:`launch.run_session`'s (None: pinned when the rig's processes spin).
    ``post(record)``, if given, reads the record before it goes; its result is ``info["post"]``.
    ``attach(over)``, if given, is started with the processes (``over``: the run's private ``--set``
    values) and returns a function that stops it and says what it saw (``info["attached"]``)."""
    rig, over = launch.load_private(rig_arg, list(overrides), f"bench-{mode}")
    counted: dict = {}
    threads = []
    attached: dict = {}

    def during(procs):
        roles = dict(zip(ROLES, [procs[1], procs[0], procs[2]]))      # started: device, gateway, controller
        if attach is not None:
            attached["stop"] = attach(over)
        if profile:
            return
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
                                         during=during, keep=keep, pin=pin)
            for t in threads:
                t.join(5)
            if "stop" in attached:
                attached["seen"] = attached.pop("stop")()
            res, s = gw.last_json() or {}, summary(rec)
            posted = post(rec) if post is not None else None
    finally:
        if profile:
            _restore_env(PROFILE_ENV, old)
    dev = keep["virtual"].last_json() or {}
    breakdown = _breakdown(res, dev, ctl, counted)
    extra_info = {"carrier": res.get("carrier", rig.transport.describe()), "controller": controller,
                  "placement": keep.get("placement")}
    if "syscalls_unavailable" in counted:
        extra_info["syscalls_unavailable"] = counted["syscalls_unavailable"]
    elif not profile:
        extra_info["syscalls_window_s"] = counted.get("syscalls_window_s")
    if post is not None:
        extra_info["post"] = posted
    if attach is not None:
        extra_info["attached"] = attached.get("seen")
    if profile:
        extra_info["profiles"] = sorted(f"{profile}/{r}.txt" for r in ROLES if os.path.exists(f"{profile}/{r}.txt"))
    return res, s, {"breakdown": breakdown, **extra_info}


def _restore_env(name: str, old: str | None) -> None:
    """Set environment variable ``name`` back to ``old`` (None: remove it)."""
    if old is None:
        os.environ.pop(name, None)
    else:
        os.environ[name] = old


def _breakdown(res: dict, dev: dict, ctl, counted: dict) -> dict:
    """Per role, what its process measured of itself (``process``), with its system calls per sample where counted."""
    breakdown = {"gateway": res.get("process"), "device": dev.get("process"),
                 "controller": (ctl.last_json() or {}).get("process")}
    for role, n in counted.get("syscalls", {}).items():
        if breakdown.get(role) is not None:
            breakdown[role]["syscalls"] = n
    return breakdown


def attach_scope(over: list[str], rig_arg: str):
    """``hil scope`` on the run's gateway with one page connected (a WebSocket client in a thread
    of this process, reading what a browser would): returns its stopper for :func:`_run`."""
    import json
    import sys

    from websockets.sync.client import connect
    cmd = [sys.executable, "-m", "hiltools", "scope", "--rig", rig_arg, "--port", "0"]
    for o in over:
        cmd += ["--set", o]
    scope = launch._spawn("scope", cmd, "SCOPE")
    url = scope.ready_line.split()[1].replace("http://", "ws://") + "ws"
    seen = {"updates": 0, "points": 0, "states": {}}
    done = threading.Event()

    def page():
        try:
            with connect(url, max_size=1 << 24, open_timeout=10) as ws:
                t0 = time.monotonic()
                while not done.is_set():
                    try:
                        m = json.loads(ws.recv(timeout=1.0))
                    except TimeoutError:
                        continue
                    seen["updates"] += 1
                    seen["points"] += len(m.get("k", ()))
                    seen["states"][m["state"]] = seen["states"].get(m["state"], 0) + 1
                seen["updates_per_s"] = round(seen["updates"] / (time.monotonic() - t0), 1)
        except Exception as exc:
            seen["error"] = f"{type(exc).__name__}: {exc}"
    t = threading.Thread(target=page, daemon=True)
    t.start()

    def stop():
        done.set()
        t.join(5)
        scope.stop()
        return seen
    return stop


def bench_loop(args) -> dict:
    if getattr(args, "scope", False):
        return _bench_loop_with_scope(args)
    return _bench_loop(args)


def _bench_loop_with_scope(args) -> dict:
    """The realtime loop twice in one command, without and then with ``hil scope`` attached (one
    page connected): the figures of each and their ratios (with / without)."""
    import copy
    plain = copy.copy(args)
    plain.scope = False
    without = _bench_loop(plain)
    with_scope = _bench_loop(args, attach=lambda over: attach_scope(over, args.rig))
    keys = ("p50_late_us", "p99_late_us", "late_commands", "missed", "p50_turnaround_us", "p99_turnaround_us")
    ratio = {k: (round(with_scope[k] / without[k], 2) if without.get(k) else None) for k in keys}
    cpu = [(r.get("breakdown") or {}).get("gateway") or {} for r in (without, with_scope)]
    if cpu[0].get("cpu_us") and cpu[1].get("cpu_us"):
        ratio["gateway_cpu_us_per_sample"] = round(cpu[1]["cpu_us"] / cpu[0]["cpu_us"], 2)
    return {"without_scope": without, "with_scope": with_scope, "ratio_with_to_without": ratio,
            "scope_page": with_scope.get("attached")}


def _bench_loop(args, attach=None) -> dict:
    extra = []
    if args.rt_priority is not None:
        extra += ["--rt-priority", str(args.rt_priority)]
    if args.cpu is not None:
        extra += ["--cpu", str(args.cpu)]
    monitor = StallMonitor(args.duration + 60.0)
    stalls: list = []

    def post(rec):
        stalls.extend(monitor.stop_now())
        return attribute_skips(rec, stalls), attribute_late_commands(rec, stalls)

    try:
        res, s, info = _run(args.rig, "realtime", args.duration, "pid", [], extra, getattr(args, "overrides", []),
                            getattr(args, "profile", None), 2.0, pin=True if getattr(args, "pin", False) else None, post=post,
                            attach=attach)
    finally:
        monitor.kill()
    skips, late = info.pop("post")
    t = s["timing"]
    return {
        "p50_late_us": t["p50_late_us"], "p99_late_us": t["p99_late_us"], "max_late_us": round(t["max_late_us"], 1),
        "missed": res.get("timing", {}).get("skipped_slots"), "late_commands": s["missed_commands"],
        "samples_with_late_inputs": s["samples_with_late_inputs"],
        "out_of_step_heartbeats": res.get("timing", {}).get("out_of_step_heartbeats"),
        "samples": s["samples"], "p50_turnaround_us": t["p50_turnaround_us"], "p99_turnaround_us": t["p99_turnaround_us"],
        "duration_s": args.duration, "faults": s["faults_seen"], "realtime_setup": res.get("realtime_setup"),
        "aim_p99_late_us": 50.0,
        "stalls": {"seen": len(stalls), "longest_ms": round(1e3 * max((g for _, g, _ in stalls), default=0.0), 2),
                   "over_ms": round(1e3 * sum(g for _, g, _ in stalls), 1),
                   "seen_per_cpu": {str(c): sum(1 for *_, cc in stalls if cc == c) for c in sorted({c for *_, c in stalls}, key=str)}},
        "skipped_slots_in_stalls": skips, "late_commands_in_stalls": late, **info,
    }


def bench_lockstep(args) -> dict:
    """One lockstep run, or ``args.repeat`` of them one after another: then the median run's figures
    (by ``realtime_factor``) with every run's factor beside them (``runs``), since this VM's
    neighbours move one run's figure by 15-30 %."""
    n = max(1, getattr(args, "repeat", 1) or 1)
    results = [_bench_lockstep_once(args) for _ in range(n)]
    if n == 1:
        return results[0]
    factors = [r["realtime_factor"] for r in results]
    median = sorted(results, key=lambda r: r["realtime_factor"])[(n - 1) // 2]
    return {**median, "runs": factors, "median_of": n, "min_realtime_factor": min(factors),
            "max_realtime_factor": max(factors)}


def _bench_lockstep_once(args) -> dict:

    machine = load_rig(args.rig, getattr(args, "overrides", [])).machine
    name, sets = LOCKSTEP_CONTROLLERS.get(machine, ("playback", None))
    controller = getattr(args, "controller", None) or name
    if controller == "playback":
        settings = ["signal=steps", "amplitude_V=3.0", f"duration_s={args.duration}", "repeat=true"]
    else:
        settings = sets(args.duration) if controller == name and sets else []
    settings += list(getattr(args, "controller_set", []) or [])
    # the run ends when the controller leaves (the HMPC is done when the PMAC program is): the
    # samples measured are the ones a controller served
    res, s, info = _run(args.rig, "lockstep", args.duration, controller, settings, extra=["--stop-on-bye"],
                        overrides=getattr(args, "overrides", []), profile=getattr(args, "profile", None),
                        pin=not getattr(args, "no_pin", False))
    # wall time from the first sample to the last (not the start-up: process launch, join, hello)
    return {"realtime_factor": round(s["duration_s"] / max(1e-9, s["wall_span_s"]), 2), "samples": s["samples"],
            "simulated_s": s["duration_s"], "wall_s": round(s["wall_span_s"], 3), "missed_commands": s["missed_commands"],
            "faults": s["faults_seen"], "aim_realtime_factor": 10.0 if machine == "cnc" else 5.0, **info}
