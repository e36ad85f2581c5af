"""``hil bench resume``: restart-and-reset cycles of a realtime CNC run, beside busy processes.

What an operator does when a device dies mid-move: the virtual CNC is SIGKILLed while the PID
tracks its sine (``stale_sensor`` holds the outputs safe), started again (it comes back at 0 mm: an
``input_jump``), and ``hil reset`` is given twice, as a person would. Each cycle is measured from
the gateway's record: the largest step of any applied output between two served samples, from the
sample before each reset to ``--window`` samples after it (V); how many of those samples the
supervisor's ramp or slew changed the controller's command, and by how much at most (what the
limiter held back: a step it hid is there); and every fault latched other than the
``stale_sensor`` the kill causes (a spurious fault: the machine did not do it). ``--rt-priority``
and ``--pin`` give the three processes SCHED_FIFO and the gateway a CPU of its own (a refused
SCHED_FIFO is an error, not a quieter run).

``--busy N`` starts N processes that spin at normal priority for the whole run (default: one per
CPU this process may use), the load a lab PC has beside its gateway; ``--busy 0`` runs alone.

The JSON: ``cycles`` (per cycle: the kill's sample, its resets', ``max_step_V``, ``slewed_rows``,
``held_back_V``), ``max_step_V`` over all, ``spurious_faults`` (their kinds and counts), the whole
run's applied steps, its samples, skipped slots and late commands, the gateway's exit code, and
``ok`` (every cycle reset, ``max_step_V`` at most ``--max-step`` and no spurious fault).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from hillink import protocol

from . import launch, records

#: the fault the kill causes, and the one a restarted device's jump is, on its own input
EXPECTED = ("stale_sensor",)
SPIN = "import signal, sys\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(0))\nwhile True:\n    pass\n"


def _busy(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(n)]


def _wait(eps, pred, what: str, timeout_s: float = 30.0) -> dict:
    st, ok = protocol.wait_status(eps.status, pred, timeout_s, 0.05, 10.0)
    if not ok:
        raise RuntimeError(f"hil bench resume: waited {timeout_s:g} s for {what}; the gateway said "
                           f"{None if st is None else {k: st.get(k) for k in ('sample', 'faults')}}")
    return st


def _cycle(i: int, cfg, rig_arg: str, over: list[str], procs: dict, say, adopt) -> int:
    """One kill, restart and double reset; the sample served just before the kill. ``adopt(proc)``:
    given the restarted device (its priority and CPU, as the first one's)."""
    eps = cfg.gateway.endpoints
    # killed away from 0 mm, where the restarted plant comes back (a jump the gateway must see)
    _wait(eps, lambda st: not st["faults"] and abs(st["drivers"]["inputs"]["x"]["position_mm"]) > 0.3,
          "the axis beyond 0.3 mm with no fault")
    kill_k = int(protocol.request(eps.status, {"type": "status"}, 10.0)["status"]["sample"])
    os.kill(procs["device"].popen.pid, signal.SIGKILL)
    procs["device"].popen.wait(5)
    _wait(eps, lambda st: any(f.startswith("stale_sensor") for f in st["faults"]), "stale_sensor after the kill")
    procs["device"] = launch.start_virtual(cfg, rig_arg, over)
    adopt(procs["device"])
    _wait(eps, lambda st: st["drivers"]["inputs"]["x"]["age_samples"] == 0, "the restarted device's answers")
    time.sleep(0.3)                     # an operator reads the status before resetting
    ks = []
    for _ in range(2):
        res = protocol.request(eps.status, {"type": "reset"}, 10.0)
        ks.append(int(res["status"]["sample"]))
        time.sleep(0.15)
    say(f"hil bench resume: cycle {i + 1}: reset at samples {ks[0]}, {ks[1]}")
    st = _wait(eps, lambda st: st["sample"] > ks[-1] + 400, "400 samples after the reset")
    if st["faults"]:
        # a fault the reset could not clear (its cause still there); the next cycle needs none
        protocol.request(eps.status, {"type": "reset"}, 10.0)
    return kill_k


#: samples between the status read before a kill and the kill's stale_sensor latch, at most (the
#: stale limit, 50, and the time the kill and the status answer take on a loaded host)
KILL_LATCH_SAMPLES = 2000


def measure(record: str, window: int, kills_k: list[int] | None = None) -> dict:
    """Per cycle in the record (a kill's ``stale_sensor`` latch, then the resets until the next):
    the largest step of any applied output (V) between served rows from the row before each reset
    to ``window`` rows after it, how many of those rows the supervisor changed the controller's
    command (a ramp or a slew: ``slewed_rows``) and by how much at most (``held_back_V``); and the
    faults latched that the kill did not cause. ``kills_k``: the samples served just before each
    kill; a ``stale_sensor`` latch that is not the first after one of them is spurious too (None:
    every stale_sensor latch counts as a kill's)."""
    r = records.load_parts(record)          # (a rotating record: its parts in order)
    k, u, q = r["k"], r["applied"], r["requested"]
    stale = sorted({e["k"] for e in r["events"] if e["latched"] and e["kind"] == "stale_sensor"})
    if kills_k is None:
        kills = stale
    else:
        kills = sorted({next((s for s in stale if kk <= s <= kk + KILL_LATCH_SAMPLES), None) for kk in kills_k} - {None})
    resets = [e["k"] for e in r["events"] if e["kind"] == "reset"]
    latched = [e for e in r["events"] if e["latched"] and (e["kind"] not in EXPECTED or e["k"] not in kills)]
    cycles = []
    for n, kk in enumerate(kills):
        end = kills[n + 1] if n + 1 < len(kills) else k[-1] + 1
        mine = [kr for kr in resets if kk <= kr < end]
        worst, slewed, back = 0.0, 0, 0.0
        for kr in mine:
            first = max(int(np.searchsorted(k, kr)) - 1, 0)         # the row before the reset
            rows = slice(first, first + window + 2)
            steps = np.abs(np.diff(u[rows], axis=0))
            if steps.size:
                worst = max(worst, float(steps.max()))
            after = slice(first + 1, first + window + 2)            # (the row before: a fault's hold)
            d = np.abs(q[after] - u[after])
            d = d[np.isfinite(d)]
            slewed = max(slewed, int((d > 1e-3).sum()))
            back = max(back, float(d.max()) if d.size else 0.0)
        cycles.append({"kill_k": int(kk), "resets_k": [int(x) for x in mine], "max_step_V": round(worst, 4),
                       "slewed_rows": slewed, "held_back_V": round(back, 3)})
    whole = np.abs(np.diff(u, axis=0)).max(axis=1) if len(k) > 1 else np.zeros(1)
    return {"cycles": cycles, "spurious": [{"k": e["k"], "kind": e["kind"], "detail": e["detail"]} for e in latched],
            "samples": int(len(k)),
            "whole_run_step_V": {"p50": round(float(np.percentile(whole, 50)), 4),
                                 "p99": round(float(np.percentile(whole, 99)), 4), "max": round(float(whole.max()), 4)}}


def _check(args) -> None:
    if not 1 <= args.cycles <= 100:
        raise RuntimeError(f"--cycles must be 1..100, got {args.cycles}")
    if not 0 <= args.busy <= 64:
        raise RuntimeError(f"--busy must be 0..64, got {args.busy}")
    if not 10 <= args.window <= 10_000:
        raise RuntimeError(f"--window must be 10..10000 samples, got {args.window}")


def _stop(busy: list, procs: dict) -> None:
    for b in busy:
        b.terminate()
    for b in busy:
        try:
            b.wait(5)
        except subprocess.TimeoutExpired:
            b.kill()
    for p in reversed(list(procs.values())):
        p.stop()


def start_held(args, cfg, over: list[str], record: str, procs: dict):
    """The device, a recording realtime gateway and the PID tracking its sine started into
    ``procs`` (the caller stops them), placed by ``args.pin`` and given ``args.rt_priority``, and
    500 commands served: (priority, placement, ``adopt(dev)`` placing a restarted device the same way)."""
    procs["device"] = launch.start_virtual(cfg, args.rig, over)
    procs["gateway"] = launch.start_gateway(args.rig, over, "realtime", record, None, None,
                                            launch.REALTIME_WAIT_CONTROLLER_S)
    procs["controller"] = launch.start_controller("pid", args.rig, over, ["amplitude_mm=0.5", "frequency_hz=2.0"],
                                                  idle_exit_s=5)
    where = launch.pin_processes(procs, launch.placement(args.pin))
    # the device node stands in for hardware that answers at once: above the controller it
    # shares a CPU with (equal SCHED_FIFO priorities do not preempt each other)
    prio = launch.prioritise(procs, args.rt_priority, {"device": 1})
    refused = {r: v for r, v in (prio or {}).items() if v.startswith("not set")}
    if refused:
        raise RuntimeError(f"--rt-priority {args.rt_priority}: SCHED_FIFO refused ({refused}); it needs root or "
                           "CAP_SYS_NICE (or leave --rt-priority out)")
    _wait(cfg.gateway.endpoints, lambda st: st["controller"] is not None and st["controller"]["commands"] > 500,
          "500 commands")

    def adopt(dev):
        launch.pin_processes({"device": dev}, where)
        got = launch.prioritise({"device": dev}, args.rt_priority, {"device": 1})
        if got and got["device"].startswith("not set"):
            raise RuntimeError(f"the restarted device: {got['device']}")
    return prio, where, adopt


def _run(args, cfg, over: list[str], record: str, say, kills: list) -> tuple[dict, dict | None, dict | None]:
    """The three processes, the busy ones and the cycles: (the processes, priority, placement)."""
    procs: dict = {}
    busy: list = []
    try:
        prio, where, adopt = start_held(args, cfg, over, record, procs)
        busy = _busy(args.busy)
        for i in range(args.cycles):
            kills.append(_cycle(i, cfg, args.rig, over, procs, say, adopt))
        procs["gateway"].popen.send_signal(signal.SIGTERM)
        procs["gateway"].popen.wait(30)
        try:
            procs["controller"].popen.wait(20)          # (it leaves 5 s after its last sample)
        except subprocess.TimeoutExpired:
            pass
    finally:
        _stop(busy, procs)
    return procs, prio, where


def bench_resume(args) -> dict:
    _check(args)
    cfg, over = launch.load_private(args.rig, list(args.overrides), "resume")
    if not launch.is_virtual(cfg) or cfg.machine != "cnc":
        raise RuntimeError(f"rig {cfg.name!r}: the resume bench kills and restarts a virtual CNC (try --rig cnc-virtual)")
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if not args.json else (lambda s: None)
    tmp = tempfile.mkdtemp(prefix="hil-resume-")
    record = args.record or f"{tmp}/resume.h5"
    t0 = time.monotonic()
    try:
        kills: list[int] = []
        procs, prio, where = _run(args, cfg, over, record, say, kills)
        wall = time.monotonic() - t0
        summ = procs["gateway"].last_json() or {}
        m = measure(record, args.window, kills)
    finally:
        if args.record is None:
            shutil.rmtree(tmp, ignore_errors=True)
    cycles = [c for c in m["cycles"] if c["resets_k"]]
    kinds: dict[str, int] = {}
    for f in m["spurious"]:
        kinds[f["kind"]] = kinds.get(f["kind"], 0) + 1
    worst = max((c["max_step_V"] for c in cycles), default=None)
    timing = summ.get("timing") or {}
    out = {"rig": cfg.name, "cycles_asked": args.cycles, "busy_processes": args.busy, "window_samples": args.window,
           "priority": prio, "placement": where,
           "cycles": cycles, "max_step_V": worst, "max_step_allowed_V": args.max_step,
           "whole_run_step_V": m["whole_run_step_V"],
           "spurious_faults": kinds, "spurious_fault_events": m["spurious"][:20],
           "samples": summ.get("samples"), "recorded_rows": m["samples"],
           "skipped_slots": timing.get("skipped_slots"), "late_commands": timing.get("missed_commands"),
           "gateway_exit": procs["gateway"].popen.returncode, "wall_s": round(wall, 1),
           "record": args.record}
    out["ok"] = bool(len(cycles) == args.cycles and worst is not None and worst <= args.max_step and not kinds)
    return out


__all__ = ["bench_resume", "measure"]
