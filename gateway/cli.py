"""``hil``: the command line of the HIL gateway.

    hil rigs                          list the built-in rigs
    hil rigs show RIG [--json]        one rig, fully resolved (transport included)
    hil schema [--json]               the wire schema and the bus load of one sample per rig
    hil bench codec [--json]          encode+decode cost of one sample's frames
    hil wire selftest [--json]        two-process check of the wire through the drivers
    hil wire listen --rig RIG         decode a rig's bus through its drivers
    hil wire replay LOG --rig RIG     decode a bus log (hil gateway --bus-log, candump -L) through them
    hil virtual cnc|fef --rig RIG     serve a virtual rig's device nodes on its bus
    hil bench plant [--json]          cost of one period of each virtual plant
    hil gateway --rig RIG [--mode realtime|lockstep] [--duration S] [--record FILE] [--bus-log FILE]
    hil status --rig RIG [--json]     ask a running gateway for its state
    hil scope --rig RIG [--port P]    a live scope of a running gateway in the browser
    hil reset --rig RIG               clear the latched faults the rig allows
    hil control NAME --rig RIG        run a controller (playback, pid) against the gateway
    hil record summary FILE [--json]  what is in a record
    hil record plot FILE --out PNG    draw it
    hil record export FILE --to csv|mat|mf4   the record for spreadsheets, MATLAB, MDF tools (with units)
    hil identify cnc --rig RIG        fit tau and K of both axes through the gateway
    hil bench loop|lockstep [--json]  realtime lateness; lockstep speed (three processes)
    hil run contour ...               a Paper I run: gateway, virtual CNC, controller; metrics
    hil report contour [--out DIR]    Paper I's cases I-X and the baselines as figures
    hil build gains [--set k=v]       the hierarchical controller's gain table, a cached artifact
    hil bench gains [--json]          the gain table against the exact DARE
    hil demo contour                  cases I and V side by side
    hil regress --rig RIG [--suite S] the regression suites against a rig: report.md, junit.xml

Every command that takes ``--rig`` takes ``--set dotted.key=value`` (repeatable).
Exit codes: 0 success, 1 a check failed, 2 bad usage or configuration.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from drivers.errors import DriverError


def _add_rig(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--rig", required=required, default=None if required else "cnc-virtual",
                   help="built-in rig name (see `hil rigs`) or a path to a rig .toml")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one rig value, e.g. --set transport.channel=can1 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop gateway for manufacturing control research.")
    ap.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level (the gateway's own commands)")
    sub = ap.add_subparsers(dest="cmd", required=True)

    rigs = sub.add_parser("rigs", help="list rigs, or show one")
    rsub = rigs.add_subparsers(dest="rigs_cmd")
    show = rsub.add_parser("show", help="print one rig fully resolved")
    show.add_argument("rig")
    show.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    show.add_argument("--json", action="store_true")

    sch = sub.add_parser("schema", help="the wire schema and per-sample bus load")
    sch.add_argument("--json", action="store_true")

    bench = sub.add_parser("bench", help="benchmarks that print JSON")
    bsub = bench.add_subparsers(dest="bench_cmd", required=True)
    bc = bsub.add_parser("codec", help="encode+decode of one CNC and one FEF sample's frames")
    bc.add_argument("--json", action="store_true")
    bc.add_argument("--samples", type=int, default=5000, help="repetitions (default 5000)")
    bl = bsub.add_parser("loop", help="the realtime loop for 30 s with a controller process connected")
    bl.add_argument("--json", action="store_true")
    bl.add_argument("--duration", type=float, default=30.0, help="seconds (default 30)")
    bl.add_argument("--rig", default="cnc-virtual")
    bl.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority for the gateway")
    bl.add_argument("--cpu", type=int, default=None, help="pin the gateway to this CPU")
    bl.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    bl.add_argument("--profile", default=None, metavar="DIR", help="profile each process (pyinstrument) into DIR")
    bl.add_argument("--pin", action="store_true", help="gateway on one CPU, device node and controller on another (always with transport.wait=\"spin\")")
    bl.add_argument("--scope", action="store_true",
                    help="run it twice, without and with `hil scope` attached (one page connected): the ratio")
    bk = bsub.add_parser("lockstep", help="simulated seconds per wall second, three processes")
    bk.add_argument("--json", action="store_true")
    bk.add_argument("--duration", type=float, default=10.0, help="simulated seconds (default 10)")
    bk.add_argument("--rig", default="cnc-virtual")
    bk.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    bk.add_argument("--controller", default=None,
                    help="default: the machine's reference (cnc: hierarchical, fef: hmpc); playback: no controller work")
    bk.add_argument("--controller-set", action="append", default=[], metavar="KEY=VALUE", help="a controller setting")
    bk.add_argument("--profile", default=None, metavar="DIR", help="profile each process (pyinstrument) into DIR")
    bk.add_argument("--no-pin", action="store_true",
                    help="leave the processes to the scheduler (default: gateway on one CPU, device and controller on another)")
    bk.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="N runs one after another: the median run's figures, every run's realtime_factor in 'runs'")
    bs = bsub.add_parser("soak", help="realtime gateway, virtual rig and controller for M minutes: memory, faults, record")
    bs.add_argument("--json", action="store_true")
    bs.add_argument("--minutes", type=float, default=10.0, help="minutes of realtime run (default 10)")
    bs.add_argument("--rig", default="cnc-virtual")
    bs.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    bs.add_argument("--record", default=None, metavar="FILE", help="keep the record here (default: a temporary file)")
    bs.add_argument("--no-record", action="store_true", help="run without a record")
    bs.add_argument("--every", type=float, default=10.0, help="seconds between memory readings (default 10)")
    ky = sub.add_parser("keys", help="CURVE keys for TCP endpoints (authenticated remote clients)")
    kysub = ky.add_subparsers(dest="keys_cmd", required=True)
    ki = kysub.add_parser("init", help="make the gateway's key pair, a client's, and the allowed-clients directory")
    ki.add_argument("--dir", default=None, help="key directory (default $HIL_KEYS or ~/.config/hil/keys)")
    ki.add_argument("--client", action="append", default=[], metavar="NAME",
                    help="a client key pair NAME (repeatable; default one named 'client')")
    ki.add_argument("--force", action="store_true", help="replace existing keys (locks out clients that know the old ones)")
    ki.add_argument("--json", action="store_true")
    fz = sub.add_parser("fuzz", help="a hostile bus or client against a virtual rig (never a real one)")
    fzsub = fz.add_subparsers(dest="fuzz_cmd", required=True)
    for name, text in (("bus", "flood the rig's bus with random and forged frames during a realtime run"),
                       ("protocol", "send random msgpack messages to the gateway's control and status endpoints")):
        f = fzsub.add_parser(name, help=text)
        _add_rig(f, required=False)
        f.add_argument("--seed", type=int, default=1, help="the random seed (default 1)")
        f.add_argument("--duration", type=float, default=6.0, help="seconds of realtime run (default 6)")
        f.add_argument("--json", action="store_true")
        f.add_argument("--out", default=None, metavar="FILE", help="write the report (JSON) here too")
        if name == "bus":
            f.add_argument("--frames", type=int, default=30_000, help="frames in the flood (default 30000)")
            f.add_argument("--record", default=None, metavar="FILE", help="keep the run's record here")
        else:
            f.add_argument("--messages", type=int, default=2000, help="messages (default 2000)")
    # commands served by another package (``python -m PACKAGE``); their own parser reads the rest
    for name, pkg, text in DELEGATED:
        d = sub.add_parser(name, help=text, add_help=False)
        d.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        d.set_defaults(delegate=pkg, delegate_prefix=[name] if pkg == "experiments" else [])
    for name, pkg, text in DELEGATED_BENCH:
        d = bsub.add_parser(name, help=text, add_help=False)
        d.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        d.set_defaults(delegate=pkg, delegate_prefix=["bench", name])
    gw = sub.add_parser("gateway", help="run the gateway service in the foreground")
    _add_rig(gw)
    gw.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    gw.add_argument("--duration", type=float, default=None, help="stop after S seconds of samples")
    gw.add_argument("--record", default=None, help="write an HDF5 record to FILE")
    gw.add_argument("--bus-log", default=None, metavar="FILE",
                    help="write every frame the gateway sends and receives to FILE (.log candump -L, .asc, .blf)")
    gw.add_argument("--rt-priority", type=int, default=None, help="ask for SCHED_FIFO at this priority")
    gw.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    gw.add_argument("--wait-controller", type=float, default=None,
                    help="wait S s for a controller before the first sample (lockstep: always, default "
                         "gateway.wait_controller_s; realtime: only with this)")
    gw.add_argument("--stop-on-bye", action="store_true",
                    help="stop when the controller says bye (a run whose length the controller decides)")
    gw.add_argument("--json", action="store_true", help="print the final summary as JSON")
    sc = sub.add_parser("scope", help="a live scope of a running gateway in the browser (127.0.0.1)")
    _add_rig(sc)
    sc.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (default 8765; 0: any free one)")
    sc.add_argument("--rate", type=float, default=25.0, help="page updates a second (default 25)")
    sc.add_argument("--signals", default=None, help="signals shown first, comma-separated (default: the positions)")
    sc.add_argument("--window", type=float, default=5.0, help="seconds of signal shown (default 5)")
    st = sub.add_parser("status", help="ask a running gateway for its state")
    _add_rig(st)
    st.add_argument("--json", action="store_true")
    rs = sub.add_parser("reset", help="clear latched faults the rig allows to be cleared")
    _add_rig(rs)
    rs.add_argument("--json", action="store_true")
    pm = sub.add_parser("pmac", help="the PMAC program of a running FEF gateway")
    pmsub = pm.add_subparsers(dest="pmac_cmd", required=True)
    pms = pmsub.add_parser("start", help="start (or run again) the PMAC program at the gateway's next sample")
    _add_rig(pms)
    pms.add_argument("--json", action="store_true")
    rec = sub.add_parser("record", help="look at a record")
    rsub = rec.add_subparsers(dest="record_cmd", required=True)
    rsm = rsub.add_parser("summary", help="what is in a record")
    rsm.add_argument("file")
    rsm.add_argument("--json", action="store_true")
    rpl = rsub.add_parser("plot", help="draw a record")
    rpl.add_argument("file")
    rpl.add_argument("--out", required=True, help="PNG file to write")
    rex = rsub.add_parser("export", help="write a record as CSV, MATLAB .mat or ASAM MDF 4 (.mf4), with units")
    rex.add_argument("file")
    rex.add_argument("--to", required=True, choices=("csv", "mat", "mf4"))
    rex.add_argument("--out", default=None, help="the file to write (default: beside the record, new extension)")
    idn = sub.add_parser("identify", help="identify a rig's dynamics through the gateway")
    idn.add_argument("machine", choices=("cnc", "paste", "milling"),
                     help="cnc: tau and K of both feed axes; paste: the bulk-velocity line (Paper III); "
                          "milling: the force model, eq. (18) of Paper II (hil identify milling --help)")
    _add_rig(idn)
    idn.add_argument("--mode", choices=("realtime", "lockstep"), default="lockstep")
    idn.add_argument("--duration", type=float, default=6.0, help="seconds of excitation (default 6)")
    idn.add_argument("--devices", choices=("auto", "virtual", "none"), default="auto",
                     help="start the virtual devices (auto: when the rig is virtual)")
    idn.add_argument("--record", default=None, help="keep the record here (default: a temporary file)")
    idn.add_argument("--json", action="store_true")
    idn.add_argument("--plot", default=None, metavar="PNG", help="paste: the points and the fitted line")
    idn.add_argument("--points", type=int, default=5, help="paste: steady points over 350-700 N (default 5)")

    wire = sub.add_parser("wire", help="look at the wire")
    wsub = wire.add_subparsers(dest="wire_cmd", required=True)
    st = wsub.add_parser("selftest", help="two-process check of schema, transport and drivers")
    st.add_argument("--samples", type=int, default=500)
    st.add_argument("--json", action="store_true")
    ls = wsub.add_parser("listen", help="decode a rig's bus through its drivers")
    _add_rig(ls)
    ls.add_argument("--duration", type=float, default=5.0, help="seconds to listen (default 5)")
    rp = wsub.add_parser("replay", help="decode a bus log (--bus-log, candump -L, .asc, .blf) through a rig's drivers")
    rp.add_argument("log", help="the bus log: .log (candump -L), .asc or .blf")
    _add_rig(rp)
    rp.add_argument("--every", type=int, default=1, help="print every N-th sample (default 1: all)")
    rp.add_argument("--json", action="store_true", help="one JSON object: the rows, the counts, the rejections")
    return ap


#: (command, package, help): served by ``python -m PACKAGE``. The gateway does not import virtual_hw
#: or controllers (the import rules: docs/architecture.md): it hands the process over (``os.execv``, same PID, so signals reach it).
DELEGATED = (
    ("virtual", "virtual_hw", "serve a virtual rig: hil virtual cnc|fef --rig RIG"),
    ("control", "controllers", "run a controller: hil control NAME --rig RIG (hil control NAME --help: its settings)"),
    ("run", "experiments", "hil run contour ...: a Paper I run through the gateway"),
    ("report", "experiments", "hil report contour: Paper I's cases as figures"),
    ("demo", "experiments", "hil demo contour: cases I and V side by side"),
    ("regress", "experiments", "hil regress --rig RIG: the HIL regression suites against a rig; report and JUnit"),
    ("build", "experiments", "hil build gains|weights|empc: an off-line artifact (gain table, NMPC weights, "
                             "explicit MPC), cached"),
)
DELEGATED_BENCH = (
    ("plant", "virtual_hw", "us per period of each virtual plant"),
    ("gains", "experiments", "the gain table against the exact DARE"),
    ("empc", "experiments", "the explicit MPC against the NMPC: us per evaluation, errors, grid throughput"),
)


def _handover(args, argv: list[str]) -> None:
    """Everything after the command's own words goes to ``python -m PACKAGE`` verbatim."""
    words = args.delegate_prefix or [args.cmd]
    rest = argv[argv.index(words[0]) + len(words):]
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, "-m", args.delegate, *args.delegate_prefix, *rest])


#: (command words): served by ``python -m experiments`` with the same words (its own parser reads the rest)
DELEGATED_WORDS = (("identify", "milling"),)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    for words in DELEGATED_WORDS:
        if tuple(argv[:len(words)]) == words:
            sys.stdout.flush()
            os.execv(sys.executable, [sys.executable, "-m", "experiments", *argv])
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if getattr(args, "delegate", None):
        _handover(args, argv)
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    _setup_logging(args.verbose)
    try:
        return _run(args)
    except (DriverError, RuntimeError) as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:          # `hil rigs show ... | head`: the reader left; not an error of ours
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt:
        return 130


def _setup_logging(verbose: bool) -> None:
    """Log through a queue: the sample loop hands a record over and never waits on stderr."""
    import logging.handlers
    import queue

    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    listener = logging.handlers.QueueListener(q, handler)
    listener.start()
    import atexit
    atexit.register(listener.stop)
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(q)]
    root.setLevel(logging.DEBUG if verbose else logging.WARNING)


def _run(args) -> int:
    if args.cmd == "rigs":
        return _cmd_rigs(args)
    if args.cmd == "schema":
        return _cmd_schema(args)
    if args.cmd == "gateway":
        return _cmd_gateway(args)
    if args.cmd == "scope":
        from gateway.scope import run_scope
        if not 0 <= args.port <= 65535:
            print(f"hil: error: --port {args.port}: allowed 0-65535", file=sys.stderr)
            return 2
        try:
            return run_scope(args.rig, args.overrides, args.port, args.rate,
                             [s for s in (args.signals or "").split(",") if s], args.window)
        except ValueError as exc:
            print(f"hil: error: {exc}", file=sys.stderr)
            return 2
    if args.cmd in ("status", "reset"):
        return _cmd_status(args, reset=args.cmd == "reset")
    if args.cmd == "pmac":
        return _cmd_status(args, start=True)
    if args.cmd == "record":
        return _cmd_record(args)
    if args.cmd == "identify":
        return _cmd_identify(args)
    if args.cmd == "bench" and args.bench_cmd in ("loop", "lockstep", "soak"):
        return _cmd_bench(args)
    if args.cmd == "fuzz":
        return _cmd_fuzz(args)
    if args.cmd == "keys":
        return _cmd_keys(args)
    if args.cmd == "bench":
        from gateway.bench import bench_codec

        if args.samples < 10:
            print("hil: error: --samples must be at least 10", file=sys.stderr)
            return 2
        res = bench_codec(args.samples)
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            print(f"codec: {res['us_per_sample_cnc']} us per CNC sample, {res['us_per_sample_fef']} us per FEF sample "
                  f"(median of {res['samples']}); cantools: {res['cantools_us_per_sample_cnc']} / "
                  f"{res['cantools_us_per_sample_fef']} us; x{res['speedup_vs_cantools']} faster")
        return 0
    if args.cmd == "wire":
        from gateway import wirecheck

        if args.wire_cmd == "selftest":
            res = wirecheck.selftest(args.samples)
            if args.json:
                wirecheck.print_json(res)
            else:
                _print_selftest(res)
            return 0 if res["ok"] else 1
        if args.wire_cmd == "listen":
            wirecheck.print_json(wirecheck.listen(args.rig, args.overrides, args.duration))
            return 0
        if args.wire_cmd == "replay":
            res = wirecheck.replay(args.log, args.rig, args.overrides, args.every)
            if args.json:
                print(json.dumps(res))
            else:
                _print_replay(res)
            return 0
    raise AssertionError(args)


def _print_replay(res: dict) -> None:
    cols = ["k", "t_s", *res["signals"], *res["outputs"]]
    print(" ".join(f"{c:>12s}" for c in cols))
    for row in res["rows"]:
        cells = []
        for c in cols:
            v = row.get(c)
            cells.append(f"{'-':>12s}" if v is None else f"{v:12d}" if isinstance(v, int) else f"{v:12.6g}")
        print(" ".join(cells))
    rej = sum(n for per in res["rejected"].values() for n in per.values())
    print(f"{res['log']}: {res['frames']} frames, {res['samples']} samples on rig {res['rig']}, "
          f"{res['skipped_slots']} skipped slots, {rej} frames rejected"
          + (f" ({json.dumps(res['rejected'])})" if rej else ""))


def _cmd_gateway(args) -> int:
    from gateway.config import load_rig
    from gateway.instance import GatewayRunning
    from gateway.service import GatewayService

    rig = load_rig(args.rig, args.overrides)
    if args.duration is not None and not args.duration > 0:
        print(f"hil: error: --duration {args.duration}: must be > 0 s (leave it out to run until Ctrl-C)", file=sys.stderr)
        return 2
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
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    from gateway.safety import fault_kinds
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


def _cmd_status(args, reset: bool = False, start: bool = False) -> int:
    from gateway.config import load_rig
    from gateway.protocol import GatewayError, request

    rig = load_rig(args.rig, args.overrides)
    try:
        reply = request(rig.gateway.endpoints.status, {"type": "start" if start else "reset" if reset else "status"},
                        curve=rig.gateway.endpoints.curve)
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
    if start:
        print(f"PMAC program run {reply['run']} starts at the next sample of {st['rig']} (sample {st['sample']} now)")
        return 0
    if reset:
        r = reply["result"]
        print(f"cleared: {', '.join(r['cleared']) or 'nothing'}")
        for k, why in r["kept"].items():
            print(f"kept:    {k} ({why})")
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
    return 0


def _cmd_record(args) -> int:
    from gateway import records

    try:
        if args.record_cmd == "summary":
            s = records.summary(args.file)
            if args.json:
                print(json.dumps(s, indent=2, default=str))
            else:
                print(f"{s['file']}: rig {s['rig']}, {s['mode']}, {s['samples']} samples (k {s['first_k']}..{s['last_k']}), "
                      f"{s['duration_s']} s simulated in {s['wall_s']} s")
                print(f"  missed commands {s['missed_commands']}, skipped samples {s['skipped_samples']}, "
                      f"faults {', '.join(s['faults_seen']) or 'none'}, {s['events']} events {s['event_kinds']}")
                for n, v in s["signals"].items():
                    print(f"  {n:24s} [{v['min']}, {v['max']}] {v['unit']}")
            return 0
        if args.record_cmd == "export":
            from gateway.export import ExportError, export
            try:
                out = export(args.file, args.to, args.out)
            except ExportError as exc:
                print(f"hil: error: {exc}", file=sys.stderr)
                return 2
            print(f"wrote {out}" + (f" (and {out.with_suffix('.events.csv').name}, {out.with_suffix('.meta.json').name})"
                                    if args.to == "csv" else ""))
            return 0
        out = records.plot(args.file, args.out)
        print(f"wrote {out}")
        return 0
    except (FileNotFoundError, OSError, KeyError) as exc:
        print(f"hil: error: {args.file} is not a readable gateway record: {exc}", file=sys.stderr)
        return 2


def _cmd_identify(args) -> int:
    from gateway import launch
    from gateway.identify import identify_record

    launch.show_progress(not args.json, f"hil identify {args.machine}")
    rig, over = launch.load_private(args.rig, args.overrides, "identify")
    if args.machine == "paste":
        return _identify_paste(args, rig, over)
    if not _rig_drives(rig, "cnc", "hil identify cnc (it drives the two feed axes)"):
        return 2
    if not args.duration > 0:
        print(f"hil: error: --duration {args.duration}: must be > 0 s", file=sys.stderr)
        return 2
    start_dev = _start_devices(args, rig)
    tmp, record = _record_path(args, "identify.h5")
    launch.run_session(rig, args.rig, over, args.mode, record, args.duration, "playback", [
        "signal=steps", "amplitude_V=6.0", "min_V=1.5", "hold_min_s=0.04", "hold_max_s=0.12",
        f"duration_s={args.duration}", "seed=11"], start_devices=start_dev, timeout_s=max(120.0, 20 * args.duration))
    try:
        res = identify_record(record)
    finally:
        if tmp is not None:
            tmp.cleanup()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        for a, v in res.items():
            print(f"{a}: tau = {v['tau_s'] * 1e3:.3f} ms, K = {v['K']:.4f} (mm/s)/V "
                  f"(Coulomb {v['coulomb_mm_s']:.3f} mm/s, {v['samples_used']} samples, rms {v['fit_rms_um']:.3f} um)")
    return 0


def _rig_drives(rig, machine: str, what: str) -> bool:
    """Whether ``rig`` has what ``machine`` needs; if not, says so (refused before anything moves)."""
    from drivers.machines import need

    try:
        need(machine, {s.name: s.kind for s in rig.drivers.specs}, what)
    except ValueError as exc:
        print(f"hil: error: rig {rig.name} ({rig.machine}): {exc}", file=sys.stderr)
        return False
    return True


def _start_devices(args, rig) -> bool:
    from gateway import launch
    return args.devices == "virtual" or (args.devices == "auto" and launch.is_virtual(rig))


def _record_path(args, name: str):
    """(temporary directory or None, record path): ``--record`` if given, else a temporary file."""
    import tempfile
    if args.record is not None:
        return None, args.record
    tmp = tempfile.TemporaryDirectory(prefix="hil-identify-")
    return tmp, f"{tmp.name}/{name}"


def _identify_paste(args, rig, over) -> int:
    from gateway import launch
    from gateway.identify import identify_paste_record

    if not _rig_drives(rig, "fef", "hil identify paste (it drives the ram against the load cell)"):
        return 2
    if not 2 <= args.points <= 50:
        print(f"hil: error: --points {args.points}: allowed 2..50", file=sys.stderr)
        return 2
    start_dev = _start_devices(args, rig)
    tmp, record = _record_path(args, "paste.h5")
    # the controller decides the run's length (each point held until steady); the gateway stops at
    # its bye, or after an hour of samples at most
    print("hil identify paste: probing two forces, then ram-velocity steps held until the force is steady ...",
          file=sys.stderr, flush=True)
    gw, ctl = launch.run_session(rig, args.rig, over, args.mode, record, 3600.0, "paste-id", [f"points={args.points}"],
                                 start_devices=start_dev, gateway_extra=["--stop-on-bye"], timeout_s=1800.0)
    try:
        st = ctl.last_json() or {}
        if ctl.popen.returncode != 0 or st.get("failed"):
            print(f"hil: error: paste identification failed: {st.get('failed') or ''.join(ctl.errors[-5:])}", file=sys.stderr)
            if tmp is not None:
                print(f"hil: the record is kept in {record}", file=sys.stderr)
                tmp = None
            return 1
        res = identify_paste_record(record, st["points"])
        res["probe"] = st.get("probe")
        res["unsteady_points"] = sum(1 for p in res["points"] if not p["steady"])
        if args.plot:
            _plot_paste(res, args.plot)
    finally:
        if tmp is not None:
            tmp.cleanup()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"V_a = {res['slope_um_s_per_N']:.4f} (um/s)/N * F {res['offset_um_s']:+.2f} um/s  (R^2 {res['r2']:.4f}, "
              f"{len(res['points'])} points)")
        for p in res["points"]:
            print(f"  {p['speed_mm_s'] * 1e3:8.3f} um/s  {p['force_N']:7.1f} N  drift {p['drift_N_s']} N/s"
                  f"{'' if p['steady'] else '  (not steady: max_hold_s reached)'}")
    return 1 if res["unsteady_points"] else 0


def _plot_paste(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    F = np.array([p["force_N"] for p in res["points"]])
    V = np.array([p["speed_mm_s"] * 1e3 for p in res["points"]])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(F, V, "o", label="steady points (ram-velocity control)")
    f = np.linspace(0, max(F.max() * 1.1, 1.0), 200)
    # the bulk velocity is max(0, line): below the line's zero the paste does not flow
    ax.plot(f, np.maximum(0.0, res["slope_um_s_per_N"] * f + res["offset_um_s"]), "-",
            label=f"V_a = max(0, {res['slope_um_s_per_N']:.4f} (um/s)/N F {res['offset_um_s']:+.2f} um/s), "
                  f"R^2 {res['r2']:.4f}")
    ax.set_title("paste bulk velocity (hil identify paste)")
    ax.set_xlabel("steady extrusion force (N)")
    ax.set_ylabel("ram velocity (um/s)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _cmd_keys(args) -> int:
    from gateway.curve import init_keys

    res = init_keys(args.dir, tuple(args.client) or ("client",), args.force)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    d = res["directory"]
    print(f"keys in {d} (mode 0700){' (the existing gateway keys were kept; --force replaces them)' if res['gateway_kept'] else ''}")
    print(f"  gateway: {d}/gateway.key_secret (secret), public key {res['gateway_public_key']}")
    for name, key in res["clients"].items():
        print(f"  client {name}: {d}/{name}.key_secret (secret; give it to that client), public key {key}, allowed in {res['clients_dir']}")
    print("In the rig file's [gateway] table (TCP endpoints are served only with CURVE):")
    print(f'  curve_public_key = "{res["gateway_public_key"]}"')
    if args.dir:
        print(f'  curve_secret_file = "{d}/gateway.key_secret"\n  curve_clients_dir = "{res["clients_dir"]}"')
        print(f'  client_secret_file = "{d}/client.key_secret"    # on the client\'s machine: its own key')
    return 0


def _cmd_fuzz(args) -> int:
    from gateway import fuzz

    n = args.frames if args.fuzz_cmd == "bus" else args.messages
    if not 1 <= n <= 10_000_000:
        print(f"hil: error: --{'frames' if args.fuzz_cmd == 'bus' else 'messages'} must be 1..10000000, got {n}", file=sys.stderr)
        return 2

    def progress(i, total):
        print(f"hil fuzz {args.fuzz_cmd}: {i}/{total} sent", file=sys.stderr, flush=True)

    try:
        if args.fuzz_cmd == "bus":
            rep = fuzz.run_bus(args.rig, args.overrides, args.frames, args.seed, args.duration, args.record, progress)
        else:
            rep = fuzz.run_protocol(args.rig, args.overrides, args.messages, args.seed, args.duration, progress)
    except fuzz.NotLocal as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    fuzz.dump(rep, args.out)
    if args.json:
        print(json.dumps(rep, indent=2, default=str))
    else:
        for name, ok in rep["checks"].items():
            print(f"{'PASS' if ok else 'FAIL'}  {name}")
        print(f"hil fuzz {args.fuzz_cmd}: {'all checks passed' if rep['ok'] else 'FAILED'} ({rep['rig']}, seed {rep['seed']})")
    return 0 if rep["ok"] else 1


def _cmd_bench(args) -> int:
    from gateway import benchloop

    if args.bench_cmd == "soak":
        from gateway import launch, soak
        launch.show_progress(not args.json, "hil bench soak")
        res = soak.bench_soak(args)
        print(json.dumps(res, indent=2) if args.json else " ".join(f"{k}={v}" for k, v in res.items()))
        return 0
    from gateway import launch
    if args.bench_cmd == "lockstep" and args.repeat < 1:
        print(f"hil bench lockstep: error: --repeat {args.repeat}: at least 1", file=sys.stderr)
        return 2
    launch.show_progress(not args.json, f"hil bench {args.bench_cmd}")
    res = benchloop.bench_loop(args) if args.bench_cmd == "loop" else benchloop.bench_lockstep(args)
    print(json.dumps(res, indent=2) if args.json else " ".join(f"{k}={v}" for k, v in res.items()))
    return 0


def _cmd_rigs(args) -> int:
    from gateway.config import list_rigs, load_rig

    if args.rigs_cmd != "show":
        for name in list_rigs():
            r = load_rig(name)
            t = r.transport.describe()
            where = (f"{t['interface']}:{t['channel']}" if t["carrier"] == "can"
                     else f"shm:{t['name']}" if t["carrier"] == "shm" else f"zmq:{t['down']}")
            print(f"{name:16s} {r.machine:4s} {where:28s} {r.description}")
        return 0
    r = load_rig(args.rig, args.overrides)
    data = r.resolved()
    data["bus_load"] = r.bus_load()
    if "devices" in data:
        # the device tables are checked by the virtual devices' own reader (another package)
        cmd = [sys.executable, "-m", "virtual_hw", "show", "--rig", args.rig]
        for o in args.overrides:
            cmd += ["--set", o]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr.replace("hil virtual: error", "hil: error"))
            return 2
        data["devices_resolved"] = json.loads(proc.stdout)
    if args.json:
        print(json.dumps(data, indent=2, default=str))
    else:
        _print_toml_like(data)
    return 0


def _print_toml_like(data: dict, prefix: str = "") -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    if prefix and scalars:
        print(f"[{prefix}]")
    for k, v in scalars.items():
        print(f"{k} = {json.dumps(v)}")
    if scalars:
        print()
    for k, v in tables.items():
        _print_toml_like(v, f"{prefix}.{k}" if prefix else k)


def _cmd_schema(args) -> int:
    from gateway.config import list_rigs, load_rig
    from drivers.schema import load_schema

    schema = load_schema()
    msgs = [{"name": m.name, "id": f"0x{m.frame_id:03X}", "dlc": m.length, "senders": list(m.senders),
             "signals": [{"name": s.name, "bits": f"{s.start}|{s.length}", "signed": s.signed, "scale": s.scale,
                          "unit": s.unit, "min": s.minimum, "max": s.maximum} for s in m.signals]}
            for m in schema.messages]
    loads = {n: load_rig(n).bus_load(schema) for n in list_rigs()}
    if args.json:
        print(json.dumps({"dbc": str(schema.path), "version": schema.version, "messages": msgs, "bus_load": loads}, indent=2))
        return 0
    print(f"wire schema {schema.path} (version {schema.version})")
    for m in msgs:
        sigs = ", ".join(f"{s['name']}[{s['bits']}]{' ' + s['unit'] if s['unit'] else ''}" for s in m["signals"])
        print(f"  {m['id']} {m['name']:12s} dlc {m['dlc']}  from {'/'.join(m['senders']):40s} {sigs}")
    print("bus load of one sample (worst-case bit stuffing, the heartbeat sample):")
    for n, l in loads.items():
        print(f"  {n:16s} {l['bits_worst_sample']:4d} of {l['budget_bits']:.0f} bits = {100 * l['load_worst']:.1f} % "
              f"(mean {100 * l['load_mean']:.1f} %): {' '.join(l['frames'])}")
    return 0


def _print_selftest(res: dict) -> None:
    ok = "PASS" if res["ok"] else "FAIL"
    print(f"wire self-test across two processes: {ok}")
    print(f"  samples        {res['samples']} in {res['wall_s']} s (lockstep over udp_multicast on 127.0.0.1)")
    print(f"  x position     {res['x_position_mm']:.6f} mm (expected {res['x_position_expected_mm']:.6f}), "
          f"counter wrapped {res['x_wraps']}x")
    print(f"  x velocity     {res['x_velocity_mm_s']:.6f} mm/s (expected {res['x_velocity_expected_mm_s']:.6f})")
    print(f"  forces         {res['forces_N']} N")
    print(f"  rejected       {json.dumps(res['rejected'])}")
    print(f"  expected       {json.dumps(res['rejected_expected'])}")
    if res.get("first_mismatch"):
        print(f"  first mismatch {res['first_mismatch']}")


if __name__ == "__main__":
    sys.exit(main())
