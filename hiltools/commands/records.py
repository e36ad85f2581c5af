"""A gateway record: what is in it, a plot, an export for spreadsheets, MATLAB and MDF tools."""
from __future__ import annotations

import json
import sys

from hiltools import records
from hiltools.export import ExportError, export

from ..command import CommandError, arg, command, verb_help

verb_help("record", "look at a record")
FILE = arg("file", help="the record (.h5), as hil gateway --record wrote it")


@command("record summary", "what is in a record", FILE, arg("--json", action="store_true"))
def summary(args) -> int:
    with _readable(args.file):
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
    for p in s["integrity"]:          # exit 1: the record is not whole (README: exit codes)
        print(f"hil record summary: {args.file}: {p}", file=sys.stderr)
    return 1 if s["integrity"] else 0


@command("record plot", "draw a record", FILE, arg("--out", required=True, help="PNG file to write"))
def plot(args) -> int:
    with _readable(args.file):
        out = records.plot(args.file, args.out)
    print(f"wrote {out}")
    return 0


@command("record export", "write a record as CSV, MATLAB .mat or ASAM MDF 4 (.mf4), with units", FILE,
         arg("--to", required=True, choices=("csv", "mat", "mf4")),
         arg("--out", default=None, help="the file to write (default: beside the record, new extension)"))
def export_(args) -> int:
    with _readable(args.file):
        try:
            out = export(args.file, args.to, args.out)
        except ExportError as exc:
            raise CommandError(str(exc)) from exc
    print(f"wrote {out}" + (f" (and {out.with_suffix('.events.csv').name}, {out.with_suffix('.meta.json').name})"
                            if args.to == "csv" else ""))
    return 0


class _readable:
    """A record that cannot be read (missing, not HDF5, not a gateway record) is a usage error."""

    def __init__(self, path: str):
        self.path = path

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, exc, tb) -> bool:
        if kind is not None and issubclass(kind, (FileNotFoundError, OSError, KeyError)):
            raise CommandError(f"{self.path} is not a readable gateway record: {exc}") from exc
        return False
