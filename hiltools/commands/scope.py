"""``hil scope``: a live scope of a running gateway in the browser."""
from __future__ import annotations

from hiltools.scope import run_scope

from ..command import RIG, CommandError, arg, command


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
