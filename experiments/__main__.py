"""``python -m experiments`` (what ``hil run``, ``hil report`` and ``hil bench gains`` run).

    hil run contour --contour diamond|freeform|FILE.nc --controller hierarchical|decentralized|ccc
                    [--q Q] [--qb QB] [--rb RB] [--speed MM_S] [--size MM] [--rig RIG] [--set k=v]
                    [--mode lockstep|realtime] [--record FILE] [--json]
    hil report contour [--out DIR]
    hil bench gains [--json]
    hil demo contour
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil", description="HIL experiments through the gateway.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run").add_subparsers(dest="what", required=True).add_parser("contour", help="one Paper I run")
    r.add_argument("--contour", default="diamond", help="diamond, freeform or a G-code file (default diamond)")
    r.add_argument("--controller", default="hierarchical", choices=("hierarchical", "decentralized", "ccc"))
    r.add_argument("--q", type=float, default=None, help="contour weight (default: case I, 1e-3; 0 for decentralized)")
    r.add_argument("--qb", type=float, default=None, help="axial weight q_b (default 0.1)")
    r.add_argument("--rb", type=float, default=8.0, help="control weight r_b (default 8, Paper I)")
    r.add_argument("--speed", type=float, default=8.0, help="feed, mm/s (default 8)")
    r.add_argument("--size", type=float, default=10.0, help="path size, mm (default 10)")
    r.add_argument("--rig", default="cnc-virtual")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    r.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    r.add_argument("--record", default=None, help="keep the record here")
    r.add_argument("--json", action="store_true")
    rep = sub.add_parser("report").add_subparsers(dest="what", required=True).add_parser("contour", help="cases I-X as figures")
    rep.add_argument("--out", default="out/report")
    rep.add_argument("--no-baselines", action="store_true")
    b = sub.add_parser("bench").add_subparsers(dest="what", required=True).add_parser("gains", help="gain table accuracy and cost")
    b.add_argument("--json", action="store_true")
    d = sub.add_parser("demo").add_subparsers(dest="what", required=True).add_parser("contour", help="cases I and V side by side")
    d.add_argument("--out", default="out/demo")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from controllers.trajectories import PathError
    from drivers.errors import DriverError

    try:
        return _run(args)
    except (PathError, DriverError, ValueError, RuntimeError) as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    if args.cmd == "run":
        from .contour import RunSpec, run

        q = args.q
        if q is None:
            q = 0.0 if args.controller == "decentralized" else (1e-3 if args.controller == "hierarchical" else None)
        qb = args.qb if args.qb is not None else (0.1 if args.controller != "ccc" else None)
        m = run(RunSpec(args.contour, args.controller, q, qb, args.rb, args.speed, args.size, args.rig, args.mode,
                        tuple(args.overrides), args.record))
        if args.json:
            print(json.dumps(m, indent=2, default=str))
        else:
            _print_run(m)
        if m["faults"]:       # exit 1: a fault latched during the run
            print(f"hil run contour: faults latched during the run: {', '.join(m['faults'])}", file=sys.stderr)
            return 1
        return 0
    if args.cmd == "report":
        from .report import run_cases, write_report

        out = Path(args.out)
        res = run_cases(out, baselines=not args.no_baselines, progress=lambda s: print(s, file=sys.stderr, flush=True))
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0
    if args.cmd == "bench":
        from .gainbench import bench_gains

        res = bench_gains()
        print(json.dumps(res, indent=2) if args.json else " ".join(f"{k}={v}" for k, v in res.items()))
        return 0
    if args.cmd == "demo":
        from .report import run_cases, write_report

        out = Path(args.out)
        res = run_cases(out, cases=("I", "V"), baselines=False, progress=lambda s: print(s, file=sys.stderr, flush=True))
        a, b = res["I"], res["V"]
        print(f"{'diamond, 8 mm/s, hierarchical':36s} {'case I (q/q_b=0.01)':>20s} {'case V (q/q_b=100)':>20s}")
        rows = [("max transient e_x (um)", ("max_transient_um", "ex")), ("max transient e_y (um)", ("max_transient_um", "ey")),
                ("max transient contour (um)", ("max_transient_um", "contour")),
                ("right corner contour (um)", ("corners", "right", "contour")),
                ("right corner estimate eq.26 (um)", ("corners", "right", "contour_estimate")),
                ("steady RMS contour (um)", ("steady_rms_um", "contour")), ("saturated fraction", ("saturated_fraction",))]
        for label, keys in rows:
            va, vb = a, b
            for kk in keys:
                va, vb = va[kk], vb[kk]
            print(f"{label:36s} {va:>20} {vb:>20}")
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0
    raise AssertionError(args)


def _print_run(m: dict) -> None:
    t, s = m["max_transient_um"], m["steady_rms_um"]
    print(f"{m['controller']} on {m['contour']} (q = {m['q']}, q_b = {m['q_b']}): {m['samples']} samples, "
          f"{m['realtime_factor']}x real time, saturated {100 * m['saturated_fraction']:.1f} %, faults {m['faults'] or 'none'}")
    print(f"  max transient  ex {t['ex']} um, ey {t['ey']} um, contour {t['contour']} um (estimate {t['contour_estimate']})")
    for name, c in m["corners"].items():
        print(f"  {name:8s} corner  ex {c['ex']} um, ey {c['ey']} um, contour {c['contour']} um (estimate {c['contour_estimate']})")
    print(f"  steady RMS     ex {s['ex']} um, ey {s['ey']} um, contour {s['contour']} um")


if __name__ == "__main__":
    sys.exit(main())
