"""``hil build gains``: the hierarchical controller's gain table, built off line as a cached artifact.

The artifact is keyed by everything it depends on (the axis models, T, q, q_b, r_b, the grid and
the table's version: :mod:`controllers.gains`) and lives under ``$HIL_CACHE`` (default
``~/.cache/hil``). ``hil control hierarchical`` only loads it, and refuses a path with arcs or
curves whose table is missing, naming this command; ``hil run contour`` builds it first. Progress
goes to stderr (tqdm); the result is one JSON object (``--json``) or one line.
"""
from __future__ import annotations

import json
import sys

from controllers.base import ControllerError
from controllers.contour import TABLE_SETTINGS
from controllers.milling import MILLING_TABLE_SETTINGS

from .paper1.run import CASES, FREEFORM_CASES
from .gaintables import ensure_gains, ensure_milling_gains
from .paper2.run import HIER_CASES
from .registry import Experiment, experiment


@experiment
class BuildGains(Experiment):
    """The hierarchical controller's gain table for the given settings, as a cached artifact"""

    verb, name = "build", "gains"

    def add_arguments(self, p):
        p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                       help="hierarchical-controller settings the table depends on: q, q_b, r_b, tau_x_s, tau_y_s, "
                            "K_x, K_y, T, grid, voltage_law, smoothing (hil control hierarchical --help lists them)")
        p.add_argument("--controller", choices=("hierarchical", "milling"), default="hierarchical",
                       help="hierarchical: Paper I's contour table; milling: Paper II's force table (it needs the "
                            "force model of hil identify milling)")
        p.add_argument("--paper1", action="store_true", help="the tables of Paper I's cases VI-X (the freeform)")
        p.add_argument("--paper2", action="store_true", help="the tables of Paper II's cases I-IX (with --controller milling)")
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        milling = args.controller == "milling"
        allowed = MILLING_TABLE_SETTINGS if milling else TABLE_SETTINGS
        bad = [kv for kv in args.settings if kv.partition("=")[0].strip() not in allowed]
        if bad:
            print(f"hil build gains: error: --set {bad[0]}: the {args.controller} table depends only on {', '.join(allowed)}",
                  file=sys.stderr)
            return 2
        if args.paper1 and milling or args.paper2 and not milling:
            print("hil build gains: error: --paper1 goes with --controller hierarchical, --paper2 with --controller milling",
                  file=sys.stderr)
            return 2
        sets = [args.settings]
        if args.paper1:
            sets = [[*args.settings, f"q={CASES[c][0]}", f"q_b={CASES[c][1]}"] for c in FREEFORM_CASES]
        if args.paper2:
            sets = [[*args.settings, f"q={q}", f"q_b={qb}"] for q, qb in HIER_CASES.values()]
        try:
            out = [ensure_milling_gains(s) if milling else ensure_gains(s) for s in sets]
        except ControllerError as exc:
            print(f"hil build gains: error: {exc}", file=sys.stderr)
            return 2
        for r in out:
            if args.json:
                continue
            if not r["needed"]:
                print(f"no table needed: {r['why']}")
            else:
                how = "found" if r["cached"] else f"built in {r['build_s']} s:"
                print(f"{how} {r['path']} (q={r['q']:g}, q_b={r['q_b']:g}, r_b={r['r_b']:g}, grid {r['grid']})")
        if args.json:
            print(json.dumps(out if args.paper1 or args.paper2 else out[0], indent=2))
        return 0
