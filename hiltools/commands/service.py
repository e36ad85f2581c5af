"""``hil gateway``: the gateway service in the foreground."""
from __future__ import annotations

import json
import sys
import time

from gateway.config import load_rig
from gateway.instance import GatewayRunning
from gateway.safety import fault_kinds
from gateway.runmarker import RunMarker
from gateway.sdnotify import Notifier
from gateway.service import GatewayService

from ..command import RIG, CommandError, arg, command


@command("gateway", "run the gateway service in the foreground", RIG,
         arg("--mode", choices=("realtime", "lockstep"), default="realtime"),
         arg("--duration", type=float, default=None, help="stop after S seconds of samples"),
         arg("--record", default=None, metavar="FILE",
             help="write an HDF5 record to FILE ({rig} and {start} are filled in: one file per start)"),
         arg("--bus-log", default=None, metavar="FILE",
             help="write every frame the gateway sends and receives to FILE (.log candump -L, .asc, .blf)"),
         arg("--rt-priority", type=int, default=None, help="ask for SCHED_FIFO at this priority"),
         arg("--cpu", type=int, default=None, help="pin the loop to this CPU"),
         arg("--wait-controller", type=float, default=None,
             help="wait S s for a controller before the first sample (lockstep: always, default "
                  "gateway.wait_controller_s; realtime: only with this)"),
         arg("--stop-on-bye", action="store_true",
             help="stop when the controller says bye (a run whose length the controller decides)"),
         arg("--state-dir", default=None, metavar="DIR",
             help="leave DIR/RIG.running while it runs; a gateway that finds one left by a gateway that did "
                  "not end cleanly latches unclean_restart (a systemd unit's StateDirectory)"),
         arg("--json", action="store_true", help="print the final summary as JSON"))
def gateway(args) -> int:
    rig = load_rig(args.rig, args.overrides)
    if args.duration is not None and not args.duration > 0:
        raise CommandError(f"--duration {args.duration}: must be > 0 s (leave it out to run until Ctrl-C)")
    record = record_name(args.record, rig.name)
    svc = GatewayService(rig, args.mode, record, args.duration, rt_priority=args.rt_priority, cpu=args.cpu,
                         wait_controller_s=args.wait_controller, stop_on_bye=args.stop_on_bye, bus_log=args.bus_log)
    svc.notifier = Notifier.from_env()       # run by systemd as a Type=notify unit: READY, WATCHDOG
    marker = RunMarker(args.state_dir, rig.name) if args.state_dir else None
    if marker is not None:
        svc.unclean_previous = marker.previous()
        if svc.unclean_previous:
            print(f"hil gateway: {svc.unclean_previous} ({marker.path} is still there): unclean_restart latched, "
                  "every output safe until `hil reset`; the journal (journalctl -u UNIT) says what happened",
                  file=sys.stderr, flush=True)

    def ready(s):
        if marker is not None:
            marker.start()                   # (the rig's instance lock is held: no other gateway's marker)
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
    if marker is not None:
        marker.clean_end()                   # (an exception leaves it: the next gateway latches unclean_restart)
    if args.json:
        print(json.dumps(res, default=str), flush=True)
    else:
        t = res["timing"]
        print(f"gateway {rig.name} ({args.mode}): {res['samples']} samples, {t['missed_commands']} missed commands, "
              f"{t['skipped_slots']} skipped slots, faults: {', '.join(res['faults']) or 'none'}"
              + (f", record {record}" if record else "")
              + (f", bus log {args.bus_log} ({res['bus_log']['frames']} frames)" if res.get("bus_log") else ""))
    return exit_code(res)


def exit_code(res: dict) -> int:
    """1 (said on stderr) when a fault latched in the run, inputs never answered, or the record is not whole; else 0."""
    latched = sorted(k for k, n in res["safety"]["event_counts"].items() if k in fault_kinds() and n)
    if latched:       # exit 1: a fault latched during the run (README: exit codes)
        print(f"hil: faults latched during the run: {', '.join(latched)}", file=sys.stderr)
        return 1
    waiting = res["safety"].get("waiting_for") or []
    if waiting:       # exit 1 too: the run never had those inputs (their outputs were safe throughout)
        held = res["safety"].get("held") or {}
        print(f"hil: inputs that never answered: {', '.join(waiting)}; held safe the whole run: "
              f"{', '.join(o for o, why in held.items() if why.startswith('waiting for'))}", file=sys.stderr)
        return 1
    rec = res.get("recording")
    if rec and (rec["failed"] or rec["unrecorded"]):     # exit 1 too: the record is not whole
        print(f"hil: the record {rec['path']} holds {rec['rows']} of the {rec['served']} samples served"
              + (f" (recording failed: {rec['failed']})" if rec["failed"] else ""), file=sys.stderr)
        return 1
    return 0


def record_name(template: str | None, rig_name: str) -> str | None:
    """``--record`` with ``{rig}`` and ``{start}`` (the start, local time, ``20261222T130512``)
    filled in: a service's records, one per start, named so that a day's files sort."""
    if not template or "{" not in template:
        return template
    try:
        return template.format(rig=rig_name, start=time.strftime("%Y%m%dT%H%M%S"))
    except (KeyError, IndexError, ValueError) as exc:
        raise CommandError(f"--record {template!r}: only {{rig}} and {{start}} may be filled in ({exc})") from None
