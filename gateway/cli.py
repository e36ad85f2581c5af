"""``hil``: the command line of the HIL gateway.

    hil rigs                          list the built-in rigs
    hil rigs show RIG [--json]        one rig, fully resolved (transport included)
    hil schema [--json]               the wire schema and the bus load of one sample per rig
    hil bench codec [--json]          encode+decode cost of one sample's frames
    hil wire selftest [--json]        two-process check of the wire through the drivers
    hil wire listen --rig RIG         decode a rig's bus through its drivers
    hil virtual cnc|fef --rig RIG     serve a virtual rig's device nodes on its bus
    hil bench plant [--json]          cost of one period of each virtual plant

Every command that takes ``--rig`` takes ``--set dotted.key=value`` (repeatable).
Exit codes: 0 success, 1 a check failed, 2 bad usage or configuration.
"""
from __future__ import annotations

import argparse
import json
import logging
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
    ap.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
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
    bsub.add_parser("plant", help="us per period of each virtual plant (python -m virtual_hw bench plant)")
    sub.add_parser("virtual", help="serve a virtual rig: hil virtual cnc|fef --rig RIG (python -m virtual_hw)", add_help=False)

    wire = sub.add_parser("wire", help="look at the wire")
    wsub = wire.add_subparsers(dest="wire_cmd", required=True)
    st = wsub.add_parser("selftest", help="two-process check of schema, transport and drivers")
    st.add_argument("--samples", type=int, default=500)
    st.add_argument("--json", action="store_true")
    ls = wsub.add_parser("listen", help="decode a rig's bus through its drivers")
    _add_rig(ls)
    ls.add_argument("--duration", type=float, default=5.0, help="seconds to listen (default 5)")
    sn = wsub.add_parser("script-node", help=argparse.SUPPRESS)
    sn.add_argument("--group", required=True)
    sn.add_argument("--port", type=int, required=True)
    sn.add_argument("--samples", type=int, required=True)
    return ap


def _handover(argv: list[str]) -> None:
    """Commands served by another package's entry point. The gateway does not import virtual_hw
    or controllers (DESIGN.md): it hands the process over to ``python -m PACKAGE`` (same PID, so
    signals reach the node)."""
    if argv[:1] == ["virtual"]:
        pkg, rest = "virtual_hw", argv[1:]
    elif argv[:2] == ["bench", "plant"]:
        pkg, rest = "virtual_hw", argv
    else:
        return
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, "-m", pkg, *rest])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    _handover(argv)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return _run(args)
    except DriverError as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _run(args) -> int:
    if args.cmd == "rigs":
        return _cmd_rigs(args)
    if args.cmd == "schema":
        return _cmd_schema(args)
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

        if args.wire_cmd == "script-node":
            return wirecheck.scripted_node(args.group, args.port, args.samples)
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
    raise AssertionError(args)


def _cmd_rigs(args) -> int:
    from gateway.config import list_rigs, load_rig

    if args.rigs_cmd != "show":
        for name in list_rigs():
            r = load_rig(name)
            t = r.transport.describe()
            where = f"{t['interface']}:{t['channel']}" if t["carrier"] == "can" else f"zmq:{t['down']}"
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
