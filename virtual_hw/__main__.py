"""``python -m virtual_hw`` (what ``hil virtual`` and ``hil bench plant`` run).

    python -m virtual_hw cnc --rig cnc-virtual [--set k=v] [--duration S] [--idle-exit S]
    python -m virtual_hw fef --rig fef-virtual [...]
    python -m virtual_hw show --rig RIG [--set k=v]          the resolved [devices] as JSON
    python -m virtual_hw bench plant [--json] [--steps N]

A node process prints ``READY <rig> <transport>`` once it listens, answers SYNCs until SIGTERM or
Ctrl-C (or the given limits), then prints its final status as one JSON line.
Exit codes: 0 success, 2 bad usage or configuration.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys

from drivers.errors import DriverError
from drivers.schema import load_schema
from drivers.transport import open_transport
from hilconf.arguments import RIG, add, rig

from .bench import bench_plant
from .config import VIRTUAL  # the loaders register themselves there
from .config import load_virtual_rig
from .extruder import paste_table
from .node import NodeHost


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil virtual", description="Virtual device nodes answering on a rig's bus.")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for m in VIRTUAL.names():
        p = sub.add_parser(m, help=f"serve {VIRTUAL.help(m)} on the rig's bus")
        add(p, rig(f"{m}-virtual"))
        p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
        p.add_argument("--idle-exit", type=float, default=None, help="stop S seconds after the last SYNC")
        p.add_argument("--max-samples", type=int, default=None, help="stop after N SYNCs")
    pt = sub.add_parser("pastes", help="the paste presets: line, steady force and start-up time")
    pt.add_argument("--ram-velocity", type=float, default=0.01, help="ram velocity, mm/s (default 0.01)")
    pt.add_argument("--json", action="store_true")
    s = sub.add_parser("show", help="print a rig's virtual devices, resolved")
    add(s, RIG)
    b = sub.add_parser("bench", help="benchmarks")
    bs = b.add_subparsers(dest="bench_cmd", required=True)
    bp = bs.add_parser("plant", help="us per period of each virtual plant")
    bp.add_argument("--json", action="store_true")
    bp.add_argument("--steps", type=int, default=20000)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return _run(args)
    except DriverError as exc:
        print(f"hil virtual: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:


    if args.cmd == "bench":

        res = bench_plant(args.steps)
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            print(f"plant: {res['us_per_step_cnc']} us per CNC period ({res['us_per_step_cnc_milling']} with milling), "
                  f"{res['us_per_step_fef']} us per FEF period (median of {res['steps']})")
        return 0
    if args.cmd == "pastes":

        if not 0 < args.ram_velocity <= 3.33:
            print("hil virtual: error: --ram-velocity must be in (0, 3.33] mm/s", file=sys.stderr)
            return 2
        rows = paste_table(args.ram_velocity)
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print(f"{'paste':14s} {'slope':>7s} {'offset':>7s} {'l0':>4s} {'F_ss':>7s} {'t_full':>7s} {'t_Vr':>7s}  source")
            for r in rows:
                print(f"{r['paste']:14s} {r['slope_um_s_per_N']:7.4f} {r['offset_um_s']:7.2f} {r['l0_mm']:4.1f} "
                      f"{r['steady_force_N']:7.1f} {r['startup_full_ram_s']:7.3f} {r['startup_at_V_r_s'] or float('nan'):7.1f}  {r['source']}")
            print(f"(slope (um/s)/N, offset um/s, l0 mm, F_ss N at {args.ram_velocity} mm/s, start-up s to 99 % of F_ss "
                  "with the ram at 10 V and at V_r)")
        return 0
    if args.cmd == "show":
        print(json.dumps(load_virtual_rig(args.rig, args.overrides).describe(), indent=2))
        return 0


    cfg = load_virtual_rig(args.rig, args.overrides, machine=args.cmd)
    schema = load_schema()
    plant = cfg.build(schema)
    host = NodeHost(plant, schema, cfg.header.heartbeat_every, cfg.faults, cfg.sync)
    transport = open_transport(cfg.header.transport, role="node")
    try:
        print(f"READY {cfg.header.name} {transport.description} nodes={','.join(plant.node_names)}", flush=True)
        status = host.serve(transport, args.duration, args.idle_exit, args.max_samples)
    finally:
        transport.close()
    print(json.dumps(status, default=str), flush=True)
    return 0


if __name__ == "__main__":
    from hilconf.signals import run_main
    run_main(main)
