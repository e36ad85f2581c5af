"""The gateway service: run it in the foreground, ask a running one for its state, clear its
latched faults, start its PMAC program, watch it in the browser."""
from __future__ import annotations

import json
import sys

from gateway.config import load_rig
from gateway.instance import GatewayRunning
from gateway.safety import fault_kinds
from gateway.service import GatewayService
from hillink.protocol import GatewayError, request
from hiltools.scope import run_scope

from ..command import JSON, RIG, CommandError, arg, command, verb

verb("pmac", "the PMAC program of a running FEF gateway")


@command("gateway", "run the gateway service in the foreground", RIG,
         arg("--mode", choices=("realtime", "lockstep"), default="realtime"),
         arg("--duration", type=float, default=None, help="stop after S seconds of samples"),
         arg("--record", default=None, help="write an HDF5 record to FILE"),
         arg("--bus-log", default=None, metavar="FILE",
             help="write every frame the gateway sends and receives to FILE (.log candump -L, .asc, .blf)"),
         arg("--rt-priority", type=int, default=None, help="ask for SCHED_FIFO at this priority"),
         arg("--cpu", type=int, default=None, help="pin the loop to this CPU"),
         arg("--wait-controller", type=float, default=None,
             help="wait S s for a controller before the first sample (lockstep: always, default "
                  "gateway.wait_controller_s; realtime: only with this)"),
         arg("--stop-on-bye", action="store_true",
             help="stop when the controller says bye (a run whose length the controller decides)"),
         arg("--json", action="store_true", help="print the final summary as JSON"))
def gateway(args) -> int:
    rig = load_rig(args.rig, args.overrides)
    if args.duration is not None and not args.duration > 0:
        raise CommandError(f"--duration {args.duration}: must be > 0 s (leave it out to run until Ctrl-C)")
    svc = GatewayService(rig, args.mode, args.record, args.duration, rt_priority=args.rt_priority, cpu=args.cpu,
                         wait_controller_s=args.wait_controller, stop_on_bye=args.stop_on_bye, bus_log=args.bus_log)

    def ready(s):
        eps = s.settings.endpoints
        print(f"READY {rig.name} mode={s.mode} bus={s.bus.description} control={eps.control} "
              f"observe={eps.observe} status={eps.status}", flush=True)
        if sys.stderr.isatty() and not args.json:      # (a person at a terminal: say what it waits for)
            if s.mode == "lockstep":
                print(f"hil gateway: lockstep, waiting up to {s.wait_controller_s:g} s for a controller "
                      f"(hil control NAME --rig {args.rig}), then for the devices' first answers ...",
                      file=sys.stderr, flush=True)
            else:
                print(f"hil gateway: realtime at {1 / s.T:g} Hz; Ctrl-C stops (outputs safe, record closed)",
                      file=sys.stderr, flush=True)

    try:
        res = svc.run(on_ready=ready)
    except GatewayRunning as exc:
        raise CommandError(str(exc)) from exc
    latched = sorted(k for k, n in res["safety"]["event_counts"].items() if k in fault_kinds() and n)
    if args.json:
        print(json.dumps(res, default=str), flush=True)
    else:
        t = res["timing"]
        print(f"gateway {rig.name} ({args.mode}): {res['samples']} samples, {t['missed_commands']} missed commands, "
              f"{t['skipped_slots']} skipped slots, faults: {', '.join(res['faults']) or 'none'}"
              + (f", record {args.record}" if args.record else "")
              + (f", bus log {args.bus_log} ({res['bus_log']['frames']} frames)" if res.get("bus_log") else ""))
    if latched:       # exit 1: a fault latched during the run (README: exit codes)
        print(f"hil: faults latched during the run: {', '.join(latched)}", file=sys.stderr)
        return 1
    return 0


@command("status", "ask a running gateway for its state", RIG, JSON)
def status(args) -> int:
    return _ask(args, "status")


@command("reset", "clear latched faults the rig allows to be cleared", RIG, JSON)
def reset(args) -> int:
    return _ask(args, "reset")


@command("pmac start", "start (or run again) the PMAC program of a running FEF gateway at its next sample", RIG, JSON)
def pmac_start(args) -> int:
    return _ask(args, "start")


def _ask(args, what: str) -> int:
    """A status-endpoint request (``status``, ``reset``, ``start``) and its reply, printed."""
    rig = load_rig(args.rig, args.overrides)
    try:
        reply = request(rig.gateway.endpoints.status, {"type": what}, curve=rig.gateway.endpoints.curve)
    except GatewayError as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 1
    if reply.get("type") == "error":
        print(f"hil: error: {reply.get('reason')}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(reply, indent=2, default=str))
        return 0
    st = reply["status"]
    if what == "start":
        print(f"PMAC program run {reply['run']} starts at the next sample of {st['rig']} (sample {st['sample']} now)")
        return 0
    if what == "reset":
        r = reply["result"]
        print(f"cleared: {', '.join(r['cleared']) or 'nothing'}")
        for k, why in r["kept"].items():
            print(f"kept:    {k} ({why})")
    _print_status(st)
    return 0


def _print_status(st: dict) -> None:
    c = st["controller"]
    t = st["timing"]
    print(f"gateway {st['rig']} ({st['mode']}): sample {st['sample']}, {st['samples']} samples, up {st['uptime_s']} s")
    print(f"  controller  {'none' if c is None else (c['name'] + (' connected' if c['connected'] else ' lost'))}")
    print(f"  faults      {', '.join(st['faults']) or 'none'}")
    print(f"  timing      late p50 {t['p50_late_us']} us, p99 {t['p99_late_us']} us, max {t['max_late_us']} us; "
          f"{t['missed_commands']} missed commands, {t['skipped_slots']} skipped slots")
    bus = st.get("bus") or {}
    refused = sum(n for reasons in (bus.get("rejected") or {}).values() for n in reasons.values())
    print(f"  bus         {refused} frames refused" + (f", {bus['foreign_frames']} from another sender on the gateway's "
          f"ids {bus['foreign_ids']} (samples {bus['first_foreign_k']}-{bus['last_foreign_k']})" if bus.get("foreign_frames") else ""))
    sec = st.get("security") or {}
    if sec.get("curve"):
        print(f"  security    CURVE: {sec['accepted']} clients accepted, refused {sec['refused']}")
    for e in st["recent_events"][-5:]:
        print(f"  event       k={e['k']} {e['kind']}: {e['detail']}")


@command("scope", "a live scope of a running gateway in the browser (127.0.0.1)", RIG,
         arg("--port", type=int, default=8765, help="port on 127.0.0.1 (default 8765; 0: any free one)"),
         arg("--rate", type=float, default=25.0, help="page updates a second (default 25)"),
         arg("--signals", default=None, help="signals shown first, comma-separated (default: the positions)"),
         arg("--window", type=float, default=5.0, help="seconds of signal shown (default 5)"))
def scope(args) -> int:
    if not 0 <= args.port <= 65535:
        raise CommandError(f"--port {args.port}: allowed 0-65535")
    try:
        return run_scope(args.rig, args.overrides, args.port, args.rate,
                         [s for s in (args.signals or "").split(",") if s], args.window)
    except ValueError as exc:
        raise CommandError(str(exc)) from exc
