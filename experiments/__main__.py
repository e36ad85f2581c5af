"""``python -m experiments VERB NAME ...`` (what ``hil run``, ``hil report``, ``hil demo``,
``hil build`` and ``hil bench gains`` hand over to). The commands are the registered experiments
(:mod:`experiments.registry`)::

    hil run contour --contour diamond|freeform|FILE.nc --controller hierarchical|decentralized|ccc ...
    hil report contour [--out DIR]
    hil demo contour [--out DIR]
    hil build gains [--set q=0.1 --set q_b=1e-3 ...] [--paper1] [--json]
    hil bench gains [--json]
    hil regress --rig RIG [--suite NAME ...] [--workers N] [--out DIR]

Exit codes: 0 success, 1 a check failed (a fault latched), 2 bad usage or configuration.
"""
from __future__ import annotations

import argparse
import sys

from controllers.base import ControllerError
from controllers.trajectories import PathError
from drivers.errors import DriverError
from hilconf import RegistryError

from .registry import VERBS, discover
from .regress import main as regress_main


def _parser() -> argparse.ArgumentParser:
    reg = discover()
    ap = argparse.ArgumentParser(prog="hil", description="HIL experiments through the gateway.")
    sub = ap.add_subparsers(dest="verb", required=True)
    verbs = {}
    for key in reg:
        verb, name = key.split(" ", 1)
        if verb not in verbs:
            verbs[verb] = sub.add_parser(verb, help=VERBS[verb]).add_subparsers(dest="what", required=True)
        cls = reg.get(key)
        p = verbs[verb].add_parser(name, help=reg.help(key), description=reg.help(key))
        exp = cls()
        exp.add_arguments(p)
        p.set_defaults(experiment=exp)
    assert set(verbs) <= set(VERBS)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["regress"]:                  # hil regress: its own command line (experiments.regress)
        return regress_main(argv[1:])
    try:
        parser = _parser()
    except RegistryError as exc:            # a lab's experiment entry point that cannot be loaded or clashes
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)

    try:
        return args.experiment.main(args)
    except (PathError, DriverError, ControllerError, ValueError, RuntimeError) as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    from hilconf.signals import run_main
    run_main(main)
