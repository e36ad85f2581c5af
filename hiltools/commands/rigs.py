"""The rigs: the built-in ones, and one fully resolved (transport and virtual devices included)."""
from __future__ import annotations

import json
import subprocess
import sys

from gateway.config import list_rigs, load_rig

from ..command import OVERRIDES, arg, command


@command("rigs", "list the built-in rigs (hil rigs show RIG: one, resolved)")
def rigs(args) -> int:
    for name in list_rigs():
        r = load_rig(name)
        t = r.transport.describe()
        where = (f"{t['interface']}:{t['channel']}" if t["carrier"] == "can"
                 else f"shm:{t['name']}" if t["carrier"] == "shm" else f"zmq:{t['down']}")
        print(f"{name:16s} {r.machine:4s} {where:28s} {r.description}")
    return 0


@command("rigs show", "print one rig fully resolved",
         arg("rig", help="built-in rig name or a path to a rig .toml"), OVERRIDES, arg("--json", action="store_true"))
def show(args) -> int:
    r = load_rig(args.rig, args.overrides)
    data = r.resolved()
    data["bus_load"] = r.bus_load()
    if "devices" in data:
        # the device tables are checked by the virtual devices' own reader (its own process: a real
        # rig's gateway host need not import the virtual plants)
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
