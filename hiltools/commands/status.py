"""A running gateway, asked through its status endpoint (no part of the service is imported):
its state, a reset of its latched faults, the start of its PMAC program."""
from __future__ import annotations

import json
import sys

from gateway.config import load_rig
from hillink.protocol import GatewayError, request

from ..command import JSON, RIG, command, verb_help

verb_help("pmac", "the PMAC program of a running FEF gateway")


@command("status", "ask a running gateway for its state", RIG, JSON)
def status(args) -> int:
    return _ask(args, "status")


@command("reset", "clear latched faults the rig allows to be cleared", RIG, JSON)
def reset(args) -> int:
    return _ask(args, "reset")


@command("pmac start", "start (or run again) the PMAC program of a running FEF gateway at its next sample", RIG, JSON)
def pmac_start(args) -> int:
    return _ask(args, "start")


def _ask(args, what: str) -> int:
    """A status-endpoint request (``status``, ``reset``, ``start``) and its reply, printed."""
    rig = load_rig(args.rig, args.overrides)
    try:
        reply = request(rig.gateway.endpoints.status, {"type": what}, curve=rig.gateway.endpoints.curve)
    except GatewayError as exc:
        print(f"hil: error: {exc}", file=sys.stderr)
        return 1
    if reply.get("type") == "error":
        print(f"hil: error: {reply.get('reason')}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(reply, indent=2, default=str))
        return 0
    st = reply["status"]
    if what == "start":
        print(f"PMAC program run {reply['run']} starts at the next sample of {st['rig']} (sample {st['sample']} now)")
        return 0
    if what == "reset":
        r = reply["result"]
        print(f"cleared: {', '.join(r['cleared']) or 'nothing'}")
        for k, why in r["kept"].items():
            print(f"kept:    {k} ({why})")
    _print_status(st)
    return 0


def _print_status(st: dict) -> None:
    c = st["controller"]
    t = st["timing"]
    print(f"gateway {st['rig']} ({st['mode']}): {st.get('state', 'serving')}, sample {st['sample']}, {st['samples']} samples, "
          f"up {st['uptime_s']} s")
    print(f"  controller  {'none' if c is None else (c['name'] + (' connected' if c['connected'] else ' lost'))}")
    print(f"  faults      {', '.join(st['faults']) or 'none'}")
    held = (st.get("safety") or {}).get("held") or {}
    if held:
        print(f"  held safe   " + ", ".join(f"{o} ({why})" for o, why in held.items()))
    print(f"  timing      late p50 {t['p50_late_us']} us, p99 {t['p99_late_us']} us, max {t['max_late_us']} us; "
          f"{t['missed_commands']} missed commands, {t['skipped_slots']} skipped slots")
    bus = st.get("bus") or {}
    refused = sum(n for reasons in (bus.get("rejected") or {}).values() for n in reasons.values())
    print(f"  bus         {refused} frames refused" + (f", {bus['foreign_frames']} from another sender on the gateway's "
          f"ids {bus['foreign_ids']} (samples {bus['first_foreign_k']}-{bus['last_foreign_k']})" if bus.get("foreign_frames") else ""))
    can_ = bus.get("can")
    if can_:
        counters = "" if can_["tx_errors"] is None else f", TEC {can_['tx_errors']} REC {can_['rx_errors']}"
        print(f"  CAN         {can_['state']}{counters}; {can_['error_frames']} error frames, {can_['lost_frames']} lost "
              f"frames, {can_['bus_errors']} bus errors, {can_['restarts']} restarts, {can_['send_failures']} failed sends")
    sec = st.get("security") or {}
    if sec.get("curve"):
        print(f"  security    CURVE: {sec['accepted']} clients accepted, refused {sec['refused']}")
    for e in st["recent_events"][-5:]:
        print(f"  event       k={e['k']} {e['kind']}: {e['detail']}")
