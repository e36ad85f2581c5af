"""``hil service install``: the gateway of one rig as a systemd service (:mod:`hiltools.systemd`)."""
from __future__ import annotations

import json

from .. import systemd
from ..command import RIG, CommandError, arg, command, verb_help

verb_help("service", "run a rig's gateway as a systemd service on a lab PC")


@command("service install", "write a systemd unit (Type=notify, watchdog, restart, journal) for RIG's gateway",
         RIG,
         arg("--root", default="/", metavar="DIR", help="write under DIR instead of / (a package build, a check)"),
         arg("--user", default="hil", help="the user it runs as (not root; default hil)"),
         arg("--cpu", type=int, default=None, help="the loop's CPU (--cpu and CPUAffinity)"),
         arg("--rt-priority", type=int, default=80, help="SCHED_FIFO priority of the loop (default 80)"),
         arg("--force", action="store_true", help="replace files that exist and differ"),
         arg("--json", action="store_true"))
def install(args) -> int:
    if args.overrides:
        raise CommandError("--set does not apply here: edit the installed rig file instead "
                           "(/etc/hil/rigs/RIG.toml)")
    try:
        res = systemd.install(args.rig, args.root, args.user, args.cpu, args.rt_priority, args.force)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    ok, said = systemd.verify(res["written"][0])
    res["verified"] = {"ok": ok, "said": said}
    if args.json:
        print(json.dumps(res, indent=2))
        return 0 if ok is not False else 1
    print(f"wrote the gateway service of rig {res['rig']}:")
    for p in res["written"]:
        print(f"  {p}")
    print("systemd-analyze verify: " + ("clean" if ok else ("not available" if ok is None else f"said\n{said}")))
    print("then, as root:")
    for c in res["then"]:
        print(f"  {c}")
    return 0 if ok is not False else 1
