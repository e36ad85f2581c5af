"""The wire: its schema and bus load, a two-process self-test, a live bus and a bus log decoded
through a rig's drivers."""
from __future__ import annotations

import json

from drivers.schema import load_schema
from gateway.config import list_rigs, load_rig
from hiltools import wirecheck

from ..command import JSON, RIG, CommandError, arg, command, verb_help

verb_help("wire", "look at the wire")


@command("schema", "the wire schema and the bus load of one sample per rig", JSON)
def schema(args) -> int:
    sch = load_schema()
    msgs = [{"name": m.name, "id": f"0x{m.frame_id:03X}", "dlc": m.length, "senders": list(m.senders),
             "signals": [{"name": s.name, "bits": f"{s.start}|{s.length}", "signed": s.signed, "scale": s.scale,
                          "unit": s.unit, "min": s.minimum, "max": s.maximum} for s in m.signals]}
            for m in sch.messages]
    loads = {n: load_rig(n).bus_load(sch) for n in list_rigs()}
    if args.json:
        print(json.dumps({"dbc": str(sch.path), "version": sch.version, "messages": msgs, "bus_load": loads}, indent=2))
        return 0
    print(f"wire schema {sch.path} (version {sch.version})")
    for m in msgs:
        sigs = ", ".join(f"{s['name']}[{s['bits']}]{' ' + s['unit'] if s['unit'] else ''}" for s in m["signals"])
        print(f"  {m['id']} {m['name']:12s} dlc {m['dlc']}  from {'/'.join(m['senders']):40s} {sigs}")
    print("bus load of one sample (worst-case bit stuffing, the heartbeat sample):")
    for n, load in loads.items():
        print(f"  {n:16s} {load['bits_worst_sample']:4d} of {load['budget_bits']:.0f} bits = {100 * load['load_worst']:.1f} % "
              f"(mean {100 * load['load_mean']:.1f} %): {' '.join(load['frames'])}")
    return 0


@command("wire selftest", "two-process check of schema, transport and drivers",
         arg("--samples", type=int, default=500, help="samples (default 500, at least 10)"), JSON)
def selftest(args) -> int:
    if args.samples < 10:
        raise CommandError(f"--samples {args.samples}: at least 10")
    res = wirecheck.selftest(args.samples)
    if args.json:
        wirecheck.print_json(res)
    else:
        _print_selftest(res)
    return 0 if res["ok"] else 1


@command("wire listen", "decode a rig's bus through its drivers", RIG,
         arg("--duration", type=float, default=5.0, help="seconds to listen (default 5)"))
def listen(args) -> int:
    wirecheck.print_json(wirecheck.listen(args.rig, args.overrides, args.duration))
    return 0


@command("wire replay", "decode a bus log (--bus-log, candump -L, .asc, .blf) through a rig's drivers",
         arg("log", help="the bus log: .log (candump -L), .asc or .blf"), RIG,
         arg("--every", type=int, default=1, help="print every N-th sample (default 1: all)"),
         arg("--json", action="store_true", help="one JSON object: the rows, the counts, the rejections"))
def replay(args) -> int:
    res = wirecheck.replay(args.log, args.rig, args.overrides, args.every)
    if args.json:
        print(json.dumps(res))
    else:
        _print_replay(res)
    return 0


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
