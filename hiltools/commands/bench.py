"""Benchmarks that print JSON (``--json``): the codec, the realtime loop, lockstep speed, a soak,
the virtual plants, the gain table, the explicit MPC. Compare their figures as ratios within one
run: a shared machine is noisy."""
from __future__ import annotations

import json
import os
import sys

from hiltools import benchloop, benchrecord, launch, resume, soak
from hiltools.bench import bench_codec

from ..command import JSON, CommandError, arg, command, hand_over, rig, verb_help

verb_help("bench", "benchmarks that print JSON")
PROFILE = arg("--profile", default=None, metavar="DIR", help="profile each process (pyinstrument) into DIR")


@command("bench codec", "encode+decode of one CNC and one FEF sample's frames", JSON,
         arg("--samples", type=int, default=5000, help="repetitions (default 5000, at least 10)"))
def codec(args) -> int:
    if args.samples < 10:
        raise CommandError("--samples must be at least 10")
    res = bench_codec(args.samples)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"codec: {res['us_per_sample_cnc']} us per CNC sample, {res['us_per_sample_fef']} us per FEF sample "
              f"(median of {res['samples']}); cantools: {res['cantools_us_per_sample_cnc']} / "
              f"{res['cantools_us_per_sample_fef']} us; x{res['speedup_vs_cantools']} faster")
    return 0


@command("bench loop", "the realtime loop for 30 s with a controller process connected", JSON, *rig("cnc-virtual"),
         arg("--duration", type=float, default=30.0, help="seconds (default 30)"),
         arg("--rt-priority", type=int, default=None, help="SCHED_FIFO priority for the gateway"),
         arg("--cpu", type=int, default=None, help="pin the gateway to this CPU"), PROFILE,
         arg("--pin", action="store_true",
             help="gateway on one CPU, device node and controller on another (always with transport.wait=\"spin\")"),
         arg("--scope", action="store_true",
             help="run it twice, without and with `hil scope` attached (one page connected): the ratio"))
def loop(args) -> int:
    launch.show_progress(not args.json, "hil bench loop")
    return _print(args, benchloop.bench_loop(args))


@command("bench lockstep", "simulated seconds per wall second, three processes", JSON, *rig("cnc-virtual"),
         arg("--duration", type=float, default=10.0, help="simulated seconds (default 10)"),
         arg("--controller", default=None,
             help="default: the machine's reference (cnc: hierarchical, fef: hmpc); playback: no controller work"),
         arg("--controller-set", action="append", default=[], metavar="KEY=VALUE", help="a controller setting"),
         PROFILE,
         arg("--no-pin", action="store_true",
             help="leave the processes to the scheduler (default: gateway on one CPU, device and controller on another)"),
         arg("--repeat", type=int, default=1, metavar="N",
             help="N runs one after another: the median run's figures, every run's realtime_factor in 'runs'"))
def lockstep(args) -> int:
    if args.repeat < 1:
        raise CommandError(f"--repeat {args.repeat}: at least 1")
    launch.show_progress(not args.json, "hil bench lockstep")
    return _print(args, benchloop.bench_lockstep(args))


@command("bench soak", "realtime gateway, virtual rig and controller for M minutes: memory, faults, record", JSON,
         *rig("cnc-virtual"),
         arg("--minutes", type=float, default=10.0, help="minutes of realtime run (default 10)"),
         arg("--record", default=None, metavar="FILE", help="keep the record here (default: a temporary file)"),
         arg("--no-record", action="store_true", help="run without a record"),
         arg("--every", type=float, default=10.0, help="seconds between memory readings (default 10)"),
         arg("--restart-every", type=float, default=0.0, metavar="S",
             help="a long day: every S s the virtual CNC is killed, restarted and reset (default 0: never)"),
         arg("--busy", type=int, default=0, help="with --restart-every: processes spinning beside the run (default 0)"),
         arg("--rotate-s", type=float, default=0.0, metavar="S",
             help="with --restart-every: the record rotates every S s (gateway.record_rotate_s; default 0: one file)"),
         arg("--max-step", type=float, default=0.6, help="with --restart-every: the largest applied step allowed "
                                                         "after a reset, V (default 0.6)"),
         arg("--rt-priority", type=int, default=None, metavar="N",
             help="with --restart-every: SCHED_FIFO at N for the three processes (as a lab PC runs them)"),
         arg("--pin", action="store_true", help="with --restart-every: the gateway on one CPU, the device and the "
                                                "controller on another"))
def soak_(args) -> int:
    if args.restart_every:
        say = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
        res = soak.bench_day(args, say)
        _print(args, res)
        return 0 if res["ok"] else 1
    if args.busy or args.rotate_s or args.rt_priority is not None or args.pin:
        raise CommandError("--busy, --rotate-s, --rt-priority and --pin go with --restart-every (a long day)")
    launch.show_progress(not args.json, "hil bench soak")
    return _print(args, soak.bench_soak(args))


@command("bench resume", "device killed, restarted and reset N times beside busy processes: the applied steps after each reset",
         JSON, *rig("cnc-virtual"),
         arg("--cycles", type=int, default=10, help="kill-restart-reset cycles (default 10)"),
         arg("--busy", type=int, default=len(os.sched_getaffinity(0)),
             help="processes spinning at normal priority beside the run (default: one per CPU)"),
         arg("--window", type=int, default=200, help="samples after each reset whose applied steps count (default 200)"),
         arg("--max-step", type=float, default=0.6, help="the largest applied step allowed after a reset, V (default 0.6)"),
         arg("--rt-priority", type=int, default=None, metavar="N",
             help="SCHED_FIFO at N for the gateway, the device and the controller, every thread (root or CAP_SYS_NICE)"),
         arg("--pin", action="store_true", help="the gateway on one CPU, the device and the controller on another"),
         arg("--record", default=None, metavar="FILE", help="keep the record here (default: a temporary file)"))
def resume_(args) -> int:
    res = resume.bench_resume(args)
    _print(args, res)
    return 0 if res["ok"] else 1


@command("bench recorder", "the sample loop's gaps beside the record's writer, a thread against a process", JSON,
         arg("--trials", type=int, default=4, help="pairs of trials, thread then process (default 4)"),
         arg("--seconds", type=float, default=5.0, help="seconds a trial (default 5)"))
def recorder_(args) -> int:
    if args.trials < 1 or not 0.5 <= args.seconds <= 600:
        raise CommandError("--trials must be at least 1 and --seconds 0.5 to 600")
    res = benchrecord.bench_recorder(args.trials, args.seconds, say=(lambda *a: None) if args.json else print)
    _print(args, res)
    return 0 if res["ok"] else 1


def _print(args, res: dict) -> int:
    print(json.dumps(res, indent=2) if args.json else " ".join(f"{k}={v}" for k, v in res.items()))
    return 0


# served by other packages' command lines (imported only when they run)
hand_over("bench plant", "us per period of each virtual plant", "virtual_hw.__main__:main", ("bench", "plant"))
hand_over("bench gains", "the gain table against the exact DARE", "experiments.__main__:main", ("bench", "gains"))
hand_over("bench empc", "the explicit MPC against the NMPC: us per evaluation, errors, grid throughput",
          "experiments.__main__:main", ("bench", "empc"))
