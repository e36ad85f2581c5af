"""``hil bench soak --minutes M``: a long realtime run of the three processes, and what it costs.

The virtual rig, a realtime gateway (with a record unless ``--no-record``) and a controller (the
CNC: ``pid`` tracking its default sine; the FEF: ``pid`` on the ram) run for ``M`` minutes on a
private bus. Every ``--every`` seconds the resident memory (``VmRSS``) of each process is read from
``/proc``. The JSON gives, per process (``gateway``, ``device``, ``controller``, and ``writer``, the
record's writer process, where the gateway records with one: HDF5's buffers grow there): ``rss_start_MB``
(the first reading), ``rss_warm_MB`` (the end of the first minute, after warm-up; the first
reading for runs of a minute or less), ``rss_end_MB`` (the last reading before the gateway ends),
``rss_growth_MB`` (end - warm) and ``rss_max_MB``; the readings themselves (``rss_MB``, with
``t_s``); then the run's samples, skipped slots, late commands (samples without the controller's
command by the deadline), faults and events, and the record's size, rows and whether every sample
the gateway served is in it (``record_complete``).
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from . import launch, records, resume

WARMUP_S = 60.0


def rss_MB(pid: int) -> float | None:
    """Resident memory of process ``pid`` (``VmRSS``), MB; None once it has gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def writer_pid(gateway_pid: int) -> int | None:
    """The gateway's record-writer process (its child running ``gateway.record_writer``), or None."""
    try:
        tasks = os.listdir(f"/proc/{gateway_pid}/task")
    except OSError:
        return None
    for t in tasks:
        try:
            with open(f"/proc/{gateway_pid}/task/{t}/children") as f:
                children = f.read().split()
        except OSError:
            continue
        for c in children:
            try:
                with open(f"/proc/{c}/cmdline", "rb") as f:
                    if b"gateway.record_writer" in f.read():
                        return int(c)
            except OSError:
                continue
    return None


class _Sampler(threading.Thread):
    def __init__(self, procs: dict, every_s: float, progress=None, total_s: float = 0.0):
        super().__init__(daemon=True)
        self.procs = procs            # name -> Proc
        self.every_s = every_s
        self.t: list[float] = []
        self.rss: dict[str, list[float]] = {n: [] for n in (*procs, "writer")}
        self._writer: int | None = None
        self.stop_flag = threading.Event()
        self.progress = progress
        self.total_s = total_s

    def run(self):
        t0 = time.monotonic()
        while not self.stop_flag.is_set():
            got = {n: rss_MB(p.popen.pid) for n, p in self.procs.items()}
            if got["gateway"] is None:
                break
            if self._writer is None:
                self._writer = writer_pid(self.procs["gateway"].popen.pid)
            got["writer"] = rss_MB(self._writer) if self._writer is not None else None
            self.t.append(round(time.monotonic() - t0, 1))
            for n, v in got.items():
                self.rss[n].append(round(v, 2) if v is not None else None)
            if self.progress is not None:
                self.progress(self.t[-1], self.total_s, {n: v for n, v in got.items()})
            self.stop_flag.wait(self.every_s)


def _figures(t: list[float], xs: list) -> dict:
    pts = [(ti, x) for ti, x in zip(t, xs) if x is not None]
    if not pts:
        return {"rss_start_MB": None, "rss_warm_MB": None, "rss_end_MB": None, "rss_growth_MB": None, "rss_max_MB": None}
    warm = next((x for ti, x in pts if ti >= WARMUP_S), None)
    if warm is None or pts[-1][0] <= WARMUP_S:
        warm = pts[0][1]
    end = pts[-1][1]
    return {"rss_start_MB": pts[0][1], "rss_warm_MB": warm, "rss_end_MB": end, "rss_growth_MB": round(end - warm, 2),
            "rss_max_MB": max(x for _, x in pts)}


def bench_soak(args, progress=None) -> dict:
    minutes = float(args.minutes)
    if not 0.05 <= minutes <= 24 * 60:
        raise RuntimeError(f"--minutes must be 0.05..1440, got {minutes:g}")
    if not 0.5 <= args.every <= 600:
        raise RuntimeError(f"--every must be 0.5..600 s, got {args.every:g}")
    rig, over = launch.load_private(args.rig, list(args.overrides), "soak")
    if not launch.is_virtual(rig):
        raise RuntimeError(f"rig {rig.name!r} is not a virtual rig; the soak runs the virtual devices itself")
    ctl, settings = "pid", []
    tmp = None
    record = None
    if not args.no_record:
        record = args.record
        if record is None:
            tmp = tempfile.mkdtemp(prefix="hil-soak-")
            record = f"{tmp}/soak.h5"
    duration_s = minutes * 60.0
    state: dict = {}
    if progress is None:
        def progress(t, total, got):
            if int(t) % 60 < args.every or t == 0:
                print(f"hil bench soak: {t:5.0f}/{total:.0f} s  RSS " + "  ".join(
                    f"{n} {v:.1f} MB" for n, v in got.items() if v is not None), flush=True, file=sys.stderr)

    def during(procs):
        named = {"device": procs[0], "gateway": procs[1], "controller": procs[2]}
        s = _Sampler(named, args.every, progress, duration_s)
        s.start()
        state["sampler"] = s

    t0 = time.monotonic()
    gw, c = launch.run_session(rig, args.rig, over, "realtime", record, duration_s, ctl, settings,
                               timeout_s=duration_s + 120.0, during=during)
    wall = time.monotonic() - t0
    s: _Sampler = state["sampler"]
    s.stop_flag.set()
    s.join(5)
    summ = gw.last_json() or {}
    timing = summ.get("timing", {})
    out = {"rig": rig.name, "minutes": minutes, "wall_s": round(wall, 1), "every_s": args.every,
           "controller": ctl, "carrier": summ.get("carrier"),
           "processes": {n: _figures(s.t, s.rss[n]) for n in ("gateway", "device", "controller", "writer")
                         if n != "writer" or any(v is not None for v in s.rss[n])},
           "samples": summ.get("samples"), "skipped_slots": timing.get("skipped_slots"),
           "late_commands": timing.get("missed_commands"), "faults": summ.get("faults"),
           "event_counts": (summ.get("safety") or {}).get("event_counts"),
           "p99_late_us": timing.get("p99_late_us"), "gateway_exit": gw.popen.returncode}
    if summ.get("samples"):
        out["late_commands_pct"] = round(100.0 * (timing.get("missed_commands") or 0) / summ["samples"], 3)
    if record is not None:
        rs = records.summary(record)
        out["record"] = {"path": None if tmp else record, "size_MB": round(os.path.getsize(record) / 2**20, 2),
                         "rows": rs["samples"], "record_complete": rs["samples"] == summ.get("samples")}
        if tmp is not None:
            import shutil
            shutil.rmtree(tmp, ignore_errors=True)
    out["rss_MB"] = {"t_s": s.t, **s.rss}
    return out


def bench_day(args, say) -> dict:
    """A lab's long day (``--restart-every``): the realtime run with the record rotating every
    ``--rotate-s`` (0: one file), ``--busy`` spinning processes beside it, and every
    ``--restart-every`` s the virtual CNC killed, started again and reset twice as an operator
    would (``hil bench resume``'s cycle). Memory per process as :func:`bench_soak`; the faults no
    kill caused (``spurious_faults``), the largest applied step after each reset, and whether every
    served sample is in the record's parts."""
    minutes = float(args.minutes)
    if not 1.0 <= minutes <= 24 * 60 or not 20.0 <= args.restart_every <= 3600 or not 0 <= args.busy <= 64:
        raise RuntimeError("--minutes 1..1440, --restart-every 20..3600 s and --busy 0..64 with a long day, got "
                           f"{minutes:g}, {args.restart_every:g}, {args.busy}")
    cfg, over = launch.load_private(args.rig, list(args.overrides), "day")
    if not launch.is_virtual(cfg) or cfg.machine != "cnc":
        raise RuntimeError(f"rig {cfg.name!r}: the long day kills and restarts a virtual CNC (try --rig cnc-virtual)")
    if args.rotate_s:
        over.append(f"gateway.record_rotate_s={args.rotate_s}")
    tmp = tempfile.mkdtemp(prefix="hil-day-")
    record = args.record or f"{tmp}/day.h5"
    try:
        procs, kills, sampler = _day_run(args, cfg, over, record, minutes * 60.0, say)
        summ = procs["gateway"].last_json() or {}
        m = resume.measure(record, 200, kills)
        files = records.parts(record)
        size = sum(os.path.getsize(f) for f in files)
        problems = {f.name: records.integrity(f) for f in files}
    finally:
        if args.record is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return _day_figures(args, cfg, minutes, procs, kills, sampler, summ, m, files, size, problems)


def _day_run(args, cfg, over: list[str], record: str, duration_s: float, say) -> tuple[dict, list[int], "_Sampler"]:
    """The long day's processes, load and restart cycles: (the processes, the kills' samples, the memory sampler)."""
    procs: dict = {}
    busy: list = []
    kills: list[int] = []
    sampler = None
    try:
        _, _, adopt = resume.start_held(args, cfg, over, record, procs)
        busy = resume._busy(args.busy)
        sampler = _Sampler(procs, args.every, None, duration_s)        # (reads procs["device"] as it is replaced)
        sampler.start()
        t0 = time.monotonic()
        while True:
            due = t0 + (len(kills) + 1) * args.restart_every
            if due + 15.0 > t0 + duration_s:                          # (a cycle takes ~3 s; none cut by the end)
                break
            time.sleep(max(0.0, due - time.monotonic()))
            kills.append(resume._cycle(len(kills), cfg, args.rig, over, procs, say, adopt))
        time.sleep(max(0.0, t0 + duration_s - time.monotonic()))
        procs["gateway"].popen.send_signal(signal.SIGTERM)
        procs["gateway"].popen.wait(60)
        try:
            procs["controller"].popen.wait(20)
        except subprocess.TimeoutExpired:
            pass
    finally:
        if sampler is not None:
            sampler.stop_flag.set()
            sampler.join(5)
        resume._stop(busy, procs)
    return procs, kills, sampler


def _day_figures(args, cfg, minutes, procs, kills, sampler, summ, m, files, size, problems) -> dict:
    cycles = [c for c in m["cycles"] if c["resets_k"]]
    kinds: dict[str, int] = {}
    for f in m["spurious"]:
        kinds[f["kind"]] = kinds.get(f["kind"], 0) + 1
    worst = max((c["max_step_V"] for c in cycles), default=None)
    timing = summ.get("timing") or {}
    out = {"rig": cfg.name, "minutes": minutes, "busy_processes": args.busy, "restart_every_s": args.restart_every,
           "rt_priority": args.rt_priority, "pin": args.pin,
           "rotate_s": args.rotate_s, "restarts": len(kills), "cycles_reset": len(cycles),
           "max_step_after_reset_V": worst, "max_step_allowed_V": args.max_step,
           "spurious_faults": kinds, "spurious_fault_events": m["spurious"][:20],
           "samples": summ.get("samples"), "recorded_rows": m["samples"],
           "record_complete": m["samples"] == summ.get("samples"),
           "record_parts": len(files), "record_MB": round(size / 2**20, 2),
           "record_problems": {k: v for k, v in problems.items() if v},
           "skipped_slots": timing.get("skipped_slots"), "late_commands": timing.get("missed_commands"),
           "gateway_exit": procs["gateway"].popen.returncode,
           "processes": {n: _figures(sampler.t, sampler.rss[n]) for n in ("gateway", "device", "controller", "writer")
                         if n != "writer" or any(v is not None for v in sampler.rss[n])},
           "rss_MB": {"t_s": sampler.t, **sampler.rss}}
    out["ok"] = bool(len(cycles) == len(kills) > 0 and worst is not None and worst <= args.max_step and not kinds
                     and out["record_complete"] and not out["record_problems"])
    return out


__all__ = ["bench_soak", "bench_day", "rss_MB", "writer_pid"]
