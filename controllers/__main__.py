"""``python -m controllers NAME --rig RIG [--set k=v]`` (what ``hil control`` runs)."""
from __future__ import annotations

import argparse
import json
import sys

from hillink.protocol import GatewayError, rig_endpoints
from hilconf import RegistryError, help_text

from . import scaffold
from .base import ControllerError, parse_settings
from .registry import discover
from .runner import ControllerFailed, describe, run


def settings_help(cls) -> str:
    """The controller's settings, each with its type, default, unit and range, and its docstring."""
    import dataclasses
    import inspect
    if not dataclasses.is_dataclass(cls.Settings):
        return f"{cls.name} takes no settings"
    doc = inspect.cleandoc(cls.Settings.__doc__ or "")
    return f"settings of {cls.name} (--set KEY=VALUE):\n{help_text(cls.Settings)}" + (f"\n\n{doc}" if doc else "")


def new(argv: list[str]) -> int:
    """``hil control new NAME [--package PKG] [--out DIR]``: a lab's controller package (scaffold)."""
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="hil control new", description="Write a working controller package outside "
                                 "this repository: the controller with its settings, its entry point, a test.")
    ap.add_argument("name", help="the controller's command-line name (hil control NAME), e.g. my-hold")
    ap.add_argument("--package", default="mylab", help="the Python package to write (default mylab)")
    ap.add_argument("--out", default=None, help="the folder to write (default: ./PACKAGE)")
    args = ap.parse_args(argv)
    out = Path(args.out or args.package)
    try:
        written = scaffold.write(args.name, args.package, out)
    except scaffold.ScaffoldError as exc:
        print(f"hil control new: error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(str(p) for p in written))
    print(f"next: pip install -e {out} && python -m pytest {out / 'tests'} && hil control {args.name} --help",
          file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["new"]:
        return new(argv[1:])
    registry = discover()
    for clash in registry.clashes:          # an installed package's entry point took a controller's name
        print(f"hil control: warning: {clash}", file=sys.stderr)
    if len(argv) >= 2 and argv[0] in registry and ("--help" in argv or "-h" in argv):
        try:
            cls = registry.get(argv[0])
        except RegistryError as exc:
            print(f"hil control: error: {exc}", file=sys.stderr)
            return 2
        print(f"usage: hil control {argv[0]} --rig RIG [--set KEY=VALUE ...] [--endpoint EP] [--idle-exit S] [--json]\n")
        print(settings_help(cls))
        return 0
    ap = argparse.ArgumentParser(prog="hil control", description="Run a controller against a running gateway. "
                                 "hil control NAME --help lists NAME's settings.")
    ap.add_argument("name", choices=registry.names(), help="; ".join(f"{n}: {registry.help(n)}" for n in registry))
    ap.add_argument("--rig", required=True, help="the gateway's rig (name or .toml path), for its endpoints")
    ap.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                    help="a controller setting (hil control NAME --help lists them), or gateway.control=ENDPOINT")
    ap.add_argument("--endpoint", default=None, help="the gateway's control endpoint (default: from the rig)")
    ap.add_argument("--idle-exit", type=float, default=5.0, help="stop after S seconds without a sample")
    ap.add_argument("--connect-timeout", type=float, default=30.0)
    ap.add_argument("--no-lane", action="store_true",
                    help="samples and commands over the socket only (default: a shared-memory lane when on the gateway's host)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    gw = [s for s in args.settings if s.startswith("gateway.") or s.startswith("rig.")]
    mine = [s for s in args.settings if s not in gw]
    try:
        cls = registry.get(args.name)
        settings = parse_settings(cls.Settings, mine)
        eps = rig_endpoints(args.rig, gw)
        endpoint = args.endpoint or eps.control
        controller = cls(settings)          # heavy off-line work (gain tables) before connecting
        says = None
        if not args.json and sys.stderr.isatty():
            print(f"hil control {args.name}: connecting to {endpoint} ...", file=sys.stderr, flush=True)
            says = lambda text: print(text, file=sys.stderr, flush=True)       # noqa: E731
        res = run(controller, endpoint, idle_exit_s=args.idle_exit, connect_timeout_s=args.connect_timeout,
                  lane=False if args.no_lane else None, curve=eps.curve, status=says)
    except ControllerFailed as exc:          # its step raised: the gateway latched controller_error
        import traceback
        cause = exc.__cause__
        frames = traceback.extract_tb(cause.__traceback__) if cause is not None else []
        # the controller's own line (not the runner's or the link's: a bad command fails in send_command)
        where = next((f for f in reversed(frames) if not f.filename.endswith(("controllers/runner.py",
                                                                               "hillink/protocol.py"))), None)
        print(describe(exc.result), file=sys.stderr)
        print(f"hil control: error: {exc}" + (f" ({where.filename}:{where.lineno}, in {where.name})" if where else "")
              + "; the gateway holds every output safe (controller_error) until hil reset", file=sys.stderr)
        return 1
    except (ControllerError, GatewayError, RegistryError, ValueError, RuntimeError) as exc:
        print(f"hil control: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res) if args.json else describe(res))
    return 0


if __name__ == "__main__":
    from hilconf.signals import run_main
    run_main(main)
