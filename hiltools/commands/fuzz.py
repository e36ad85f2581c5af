"""A hostile bus or client against a virtual rig (never a real one)."""
from __future__ import annotations

import json
import sys

from hiltools import fuzz

from ..command import CommandError, arg, command, rig, verb_help

verb_help("fuzz", "a hostile bus or client against a virtual rig (never a real one)")
FUZZ_RUN = (*rig("cnc-virtual"),
       arg("--seed", type=int, default=1, help="the random seed (default 1)"),
       arg("--duration", type=float, default=6.0, help="seconds of realtime run (default 6)"),
       arg("--json", action="store_true"),
       arg("--out", default=None, metavar="FILE", help="write the report (JSON) here too"))


@command("fuzz bus", "flood the rig's bus with random and forged frames during a realtime run", FUZZ_RUN,
         arg("--frames", type=int, default=30_000, help="frames in the flood (default 30000)"),
         arg("--record", default=None, metavar="FILE", help="keep the run's record here"))
def bus(args) -> int:
    _count("frames", args.frames)
    return _report(args, "bus", fuzz.run_bus, args.frames, args.seed, args.duration, args.record)


@command("fuzz protocol", "send random msgpack messages to the gateway's control and status endpoints", FUZZ_RUN,
         arg("--messages", type=int, default=2000, help="messages (default 2000)"))
def protocol(args) -> int:
    _count("messages", args.messages)
    return _report(args, "protocol", fuzz.run_protocol, args.messages, args.seed, args.duration)


def _count(what: str, n: int) -> None:
    if not 1 <= n <= 10_000_000:
        raise CommandError(f"--{what} must be 1..10000000, got {n}")


def _report(args, what: str, run, *params) -> int:
    def progress(i, total):
        print(f"hil fuzz {what}: {i}/{total} sent", file=sys.stderr, flush=True)

    try:
        rep = run(args.rig, args.overrides, *params, progress)
    except fuzz.NotLocal as exc:
        raise CommandError(str(exc)) from exc
    fuzz.dump(rep, args.out)
    if args.json:
        print(json.dumps(rep, indent=2, default=str))
    else:
        for name, ok in rep["checks"].items():
            print(f"{'PASS' if ok else 'FAIL'}  {name}")
        print(f"hil fuzz {what}: {'all checks passed' if rep['ok'] else 'FAILED'} ({rep['rig']}, seed {rep['seed']})")
    return 0 if rep["ok"] else 1
