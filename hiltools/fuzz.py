"""``hil fuzz bus|protocol``: a hostile bus, or a hostile client, against a running virtual rig.

``bus``: the virtual rig, a realtime gateway and a controller holding the axes (``pid`` with
``amplitude_mm=0``; the FEF: ``pid`` on the ram at its start) run as three processes on a private
bus; once the controller commands, a flooder joins the bus and sends ``frames`` random frames
(seeded): 30 % on the schema's ids with random payloads of the message's length (forged
measurements, heartbeats, SYNCs and commands), the rest random standard ids, extended, remote and
error frames (on the shared-memory carrier, which carries only standard data frames, those are
random standard ids too; on the CAN stand-in an error frame is read as the controller's state, so
a forged bus-off may latch ``bus_off``: on a real bus error frames are the gateway's own
controller's, never another sender's). While it floods, ``hil status`` is asked every 0.2 s. Then the record
and the gateway's summary are checked:

- the loop survived (the gateway ran to its end and exited 0 or 1, samples kept coming) and
  every status request was answered;
- no recorded position outside the soft limits, and no recorded step faster than the encoder
  driver's ``max_speed_mm_s``;
- ``bus_intrusion`` latched within one sample of the first foreign SYNC or command frame the
  gateway received;
- every refusal counted by reason (the summary's ``bus.rejected``).

``protocol``: the same three processes; a second client sends ``messages`` random msgpack values
(seeded; maps shaped like the protocol's messages with random fields, random bytes, nested and
wide values up to the size cap) to the control and status endpoints. Checked: the loop survived,
status answered throughout, the controller kept its slot (no missed commands beyond the
watchdog's limit), and every message was refused or answered (or, past the 16 refusals a second a
connection that is not the controller's gets, counted in the gateway's `ignored_messages`).

Refused on a rig whose transport is not local (a real CAN bus or a TCP endpoint): a fuzzer has no
business on a machine that moves.
"""
from __future__ import annotations

import json
import random
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from drivers.schema import load_schema
from drivers.transport import open_transport
from gateway.config import RigConfig
from gateway.link import MAX_MESSAGE_BYTES
from hillink.protocol import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    GatewayError,
    ProtocolError,
    request,
    rig_endpoints,
    unpack,
    wait_status,
)

from . import launch, records

#: Share of the bus flood on the schema's own ids.
SCHEMA_SHARE = 0.3


class NotLocal(ValueError):
    """The rig's transport reaches beyond this host."""


def check_local(rig: RigConfig) -> None:
    t = rig.transport
    local = (t.carrier == "shm" or (t.carrier == "can" and t.interface in launch.VIRTUAL_INTERFACES
                                    and (t.interface == "virtual" or t.multicast_interface == "127.0.0.1"))
             or (t.carrier == "zmq" and all(e.startswith(("ipc://", "inproc://")) for e in (t.down, t.up))))
    if not local or not launch.is_virtual(rig):
        raise NotLocal(f"rig {rig.name!r} ({t.describe()}) is not a virtual rig on a local transport; `hil fuzz` runs only "
                       "against virtual rigs on this host (shm, the udp_multicast stand-in on 127.0.0.1, ipc ZeroMQ)")


def flood(schema, frames: int, seed: int, raw_can: bool) -> list[tuple]:
    """The flood, as ``(id, data, extended, remote, error)`` tuples (seeded)."""
    r = random.Random(seed)
    ids = [(m.frame_id, m.length) for m in schema.messages]
    out = []
    for _ in range(frames):
        if r.random() < SCHEMA_SHARE:
            fid, n = r.choice(ids)
            out.append((fid, r.randbytes(n), False, False, False))
            continue
        kind = r.random() if raw_can else 0.0
        if kind < 0.7:
            out.append((r.randrange(0x800), r.randbytes(r.randint(0, 8)), False, False, False))
        elif kind < 0.85:
            out.append((r.randrange(1 << 29), r.randbytes(r.randint(0, 8)), True, False, False))
        elif kind < 0.95:
            out.append((r.randrange(0x800), b"", False, True, False))
        else:
            out.append((r.randrange(0x800), b"", False, False, True))
    return out


class _Flooder:
    """Joins the rig's bus as another sender (on CAN, through python-can itself, so it can send
    extended, remote and error frames too)."""

    def __init__(self, rig: RigConfig):
        self.tr = open_transport(rig.transport, role="node")
        self.raw = getattr(self.tr, "_bus", None)          # the python-can bus of a CanTransport

    def send(self, fid, data, ext, remote, error) -> None:
        if self.raw is None:
            self.tr.send(fid & 0x7FF, data)
            return
        import can
        self.raw.send(can.Message(arbitration_id=fid, data=data, is_extended_id=ext, is_remote_frame=remote,
                                  is_error_frame=error, dlc=len(data), channel="hil-fuzz", check=False))

    def close(self) -> None:
        self.tr.close()


def _wait_controller(endpoint: str, timeout_s: float = 20.0) -> dict:
    st, ok = wait_status(endpoint, lambda st: (st.get("controller") or {}).get("commands", 0) > 200, timeout_s, 0.1)
    if not ok:
        raise RuntimeError(f"no controller commanded the gateway within {timeout_s} s (last status: {str(st)[:300]})")
    return st


class _StatusPoller(threading.Thread):
    def __init__(self, endpoint: str, every_s: float = 0.2):
        super().__init__(daemon=True)
        self.endpoint, self.every_s = endpoint, every_s
        self.asked = self.answered = 0
        self.samples: list[int] = []
        self.stop_flag = threading.Event()

    def run(self):
        while not self.stop_flag.is_set():
            self.asked += 1
            try:
                st = request(self.endpoint, {"type": "status"}, 1.0)["status"]
                self.answered += 1
                self.samples.append(st["samples"])
            except GatewayError:
                pass
            self.stop_flag.wait(self.every_s)


def _controller(rig: RigConfig) -> tuple[str, list[str]]:
    if rig.machine == "cnc":
        return "pid", ["amplitude_mm=0"]
    return "pid", []


def _record_checks(record: str, rig: RigConfig) -> dict:
    r = records.load(record)
    names = r["signal_names"]
    sig = r["signals"]
    k = r["k"]
    out = {"rows": int(len(k)), "positions": {}}
    soft = [s for s in rig.safety.of_kind("soft_limits")]
    limits = soft[0].limits_mm if soft else {}
    ok = True
    for spec in rig.drivers.specs:
        if spec.kind != "encoder":
            continue
        i = names.index(f"{spec.name}_mm")
        x = sig[:, i]
        good = np.isfinite(x)
        xs, ks = x[good], k[good]
        step = np.abs(np.diff(xs)) / np.maximum(np.diff(ks), 1) if len(xs) > 1 else np.zeros(0)
        allowed = spec.config.max_speed_mm_s * rig.sample_period_s + 3 * spec.config.resolution_mm
        lo, hi = limits.get(spec.name, (-np.inf, np.inf))
        d = {"min_mm": float(xs.min()) if len(xs) else None, "max_mm": float(xs.max()) if len(xs) else None,
             "max_step_mm_per_sample": float(step.max()) if len(step) else 0.0, "allowed_step_mm": allowed,
             "soft_limits_mm": [lo, hi]}
        d["inside_soft_limits"] = bool(len(xs) == 0 or (xs.min() >= lo and xs.max() <= hi))
        d["plausible_steps"] = bool(len(step) == 0 or step.max() <= allowed)
        ok = ok and d["inside_soft_limits"] and d["plausible_steps"]
        out["positions"][spec.name] = d
    out["ok"] = ok
    out["events"] = [e for e in r["events"] if e["kind"] == "bus_intrusion"][:3]
    out["k"] = k
    return out


def run_bus(rig_arg: str, overrides: list[str], frames: int = 30_000, seed: int = 1, duration_s: float = 6.0,
            record: str | None = None, progress=None) -> dict:
    """The bus flood against a realtime run of ``rig_arg`` (see the module doc); the report."""

    rig, over = launch.load_private(rig_arg, overrides, "fuzz")
    check_local(rig)
    ctl, settings = _controller(rig)
    tmp = tempfile.mkdtemp(prefix="hil-fuzz-")
    record = record or f"{tmp}/fuzz-bus.h5"
    eps = rig_endpoints(rig_arg, over)
    lines = flood(load_schema(), frames, seed, raw_can=rig.transport.carrier == "can")
    rep = {"rig": rig.name, "carrier": rig.transport.describe(), "frames": frames, "seed": seed, "record": record}

    def during(procs):
        _wait_controller(eps.status)
        poller = _StatusPoller(eps.status)
        poller.start()
        sent, flood_s = _send_flood(rig, lines, frames, progress)
        rep["flood_s"] = flood_s
        rep["sent"] = sent
        rep["status"] = _stop_poller(poller, 0.5)

    keep: dict = {}
    gw, c = launch.run_session(rig, rig_arg, over, "realtime", record, duration_s, ctl, settings, during=during, keep=keep)
    summ = gw.last_json() or {}
    bus = summ.get("bus", {})
    dev = (keep["virtual"].last_json() or {}) if "virtual" in keep else {}
    rep["device"] = {k: dev.get(k) for k in ("syncs", "sync_gaps", "missed_syncs", "refused_syncs", "second_sender", "rejected")}
    rep["gateway_exit"] = gw.popen.returncode
    rep["samples"] = summ.get("samples")
    rep["faults"] = summ.get("faults")
    rep["bus"] = bus
    rec = _record_checks(record, rig)
    ks = rec.pop("k")
    rep["record_checks"] = rec
    rep["intrusion"] = _intrusion(rec["events"], bus.get("first_foreign_k"), ks)
    rejected = bus.get("rejected", {})
    rep["checks"] = {
        **_liveness_checks(rep),
        "positions_inside_soft_limits": all(p["inside_soft_limits"] for p in rec["positions"].values()),
        "positions_plausible": all(p["plausible_steps"] for p in rec["positions"].values()),
        "bus_intrusion_within_one_sample": rep["intrusion"]["within_one_sample"],
        "refusals_counted_by_reason": bool(rejected) and all(isinstance(v, dict) and v for v in rejected.values()),
    }
    rep["ok"] = all(rep["checks"].values())
    return rep


def _send_flood(rig: RigConfig, lines: list[tuple], frames: int, progress) -> tuple[int, float]:
    """Send the flood's frames onto the rig's bus as another sender; ``(frames sent, seconds it took)``."""
    fl = _Flooder(rig)
    t0 = time.perf_counter()
    sent = 0
    try:
        for i, f in enumerate(lines):
            try:
                fl.send(*f)
                sent += 1
            except Exception:            # a full send buffer: the flood goes on
                time.sleep(0.0005)
            if progress is not None and i % 5000 == 0:
                progress(i, frames)
    finally:
        fl.close()
    return sent, round(time.perf_counter() - t0, 3)


def _stop_poller(poller: _StatusPoller, settle_s: float) -> dict:
    """Wait ``settle_s`` s, stop the status poller; what it asked, what was answered, whether samples advanced."""
    time.sleep(settle_s)
    poller.stop_flag.set()
    poller.join(3)
    return {"asked": poller.asked, "answered": poller.answered,
            "samples_advanced": bool(len(poller.samples) > 1 and poller.samples[-1] > poller.samples[0])}


def _intrusion(events: list, first, ks) -> dict:
    """When ``bus_intrusion`` latched against the first foreign frame's sample ``first``, and whether within one sample."""
    latched = [e for e in events if e["latched"]]
    # a foreign frame taken in sample k's measurements latches in k; one taken after k's commands
    # went out (the late answers read after the DAC frames) latches in the next sample served,
    # which after a flood's stall may be a few slots on: either way no command but safe ones follows
    later = ks[ks > first] if first is not None else ks[:0]
    next_k = int(later[0]) if len(later) else None
    out = {"first_foreign_k": first, "latched_k": latched[0]["k"] if latched else None,
           "next_sample_served": next_k}
    out["within_one_sample"] = bool(
        latched and first is not None and first <= latched[0]["k"] and (latched[0]["k"] == first or latched[0]["k"] == next_k))
    return out


def _liveness_checks(rep: dict) -> dict:
    """The checks both fuzzers make: the loop survived, and every status request was answered."""
    return {
        "loop_alive": rep["gateway_exit"] in (0, 1) and bool(rep["samples"]) and rep["status"]["samples_advanced"],
        "status_answered": rep["status"]["answered"] == rep["status"]["asked"] and rep["status"]["asked"] > 0,
    }


def protocol_messages(n: int, seed: int) -> list[bytes]:
    """``n`` random client messages (seeded), each within the size cap."""
    import msgpack

    r = random.Random(seed)
    fields = ("type", "v", "k", "u", "d", "name", "role", "outputs", "trace", "lane")

    def value(depth=0):
        c = r.random()
        if depth > 3 or c < 0.5:
            return r.choice([None, True, False, r.randint(-2**63, 2**63 - 1), r.random() * 1e9, float("nan"),
                             float("inf"), "x" * r.randint(0, 50), r.randbytes(r.randint(0, 20)), "u_x"])
        if c < 0.75:
            return [value(depth + 1) for _ in range(r.randint(0, 6))]
        return {r.choice(fields + ("zz", 1)): value(depth + 1) for _ in range(r.randint(0, 5))}

    out = []
    for _ in range(n):
        c = r.random()
        if c < 0.15:
            data = r.randbytes(r.randint(0, 300))
        elif c < 0.2:                                  # deep nesting, built as bytes
            data = (b"\x83" + msgpack.packb("v") + msgpack.packb(PROTOCOL_VERSION) + msgpack.packb("type")
                    + msgpack.packb("command") + msgpack.packb("u") + b"\x91" * r.randint(100, 5000) + b"\x90")
        else:
            msg = {f: value() for f in r.sample(fields, r.randint(0, 6))}
            msg["type"] = r.choice(MESSAGE_TYPES) if r.random() < 0.9 else value()
            if r.random() < 0.9:
                msg["v"] = PROTOCOL_VERSION
            try:
                data = msgpack.packb(msg, use_bin_type=True)
            except (OverflowError, ValueError, TypeError):
                data = r.randbytes(10)
        out.append(data[:MAX_MESSAGE_BYTES])
    return out


def run_protocol(rig_arg: str, overrides: list[str], messages: int = 2000, seed: int = 1, duration_s: float = 6.0,
                 progress=None) -> dict:
    """Random client messages against a realtime run of ``rig_arg`` (see the module doc); the report."""
    import zmq

    rig, over = launch.load_private(rig_arg, overrides, "fuzz")
    check_local(rig)
    ctl, settings = _controller(rig)
    eps = rig_endpoints(rig_arg, over)
    data = protocol_messages(messages, seed)
    rep = {"rig": rig.name, "messages": messages, "seed": seed}
    expected = sum(not _silent(d) for d in data)

    def during(procs):
        _wait_controller(eps.status)
        poller = _StatusPoller(eps.status)
        poller.start()
        replies, st_answered = _send_messages(zmq, eps, data, messages, progress)
        rep["replies"] = replies
        rep["expected_replies"] = expected
        rep["status_socket"] = {"asked": len(range(0, messages, 50)), "answered": st_answered}
        rep["status"] = _stop_poller(poller, 0.3)

    gw, c = launch.run_session(rig, rig_arg, over, "realtime", None, duration_s, ctl, settings, during=during)
    summ = gw.last_json() or {}
    rep["gateway_exit"] = gw.popen.returncode
    rep["samples"] = summ.get("samples")
    rep["faults"] = summ.get("faults")
    rep["refused_messages"] = summ.get("timing", {}).get("refused_messages")
    # a connection that is not the controller's is answered 16 times a second; the rest are counted
    rep["ignored_messages"] = summ.get("timing", {}).get("ignored_messages", 0)
    rep["controller"] = summ.get("controller")
    rep["checks"] = {
        **_liveness_checks(rep),
        "status_socket_answered_garbage": rep["status_socket"]["answered"] == rep["status_socket"]["asked"],
        "controller_kept_its_slot": bool(rep["controller"]) and rep["controller"].get("name") == ctl
                                    and "watchdog" not in (rep["faults"] or []),
        # (an unread one may have been a bye, which is not answered: at most all of them)
        "every_message_answered_or_refused": expected <= rep["replies"] + rep["ignored_messages"] <= messages,
    }
    rep["ok"] = all(rep["checks"].values())
    return rep


def _silent(d: bytes) -> bool:
    """True for a well-formed bye: it is taken without an answer."""
    try:
        return unpack(d)["type"] == "bye"
    except ProtocolError:
        return False


def _send_messages(zmq, eps, data: list[bytes], messages: int, progress) -> tuple[int, int]:
    """Send ``data`` to the control endpoint (every 50th also to the status one, a fresh REQ each
    time), then collect replies for 1 s; ``(control replies, status answers)``. ``zmq``: the module."""
    ctx = zmq.Context.instance()
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(eps.control)
    replies = 0
    st_answered = 0
    try:
        for i, d in enumerate(data):
            dealer.send(d)
            while dealer.poll(0):
                dealer.recv()
                replies += 1
            if i % 50 == 0:                   # the status socket too: a fresh REQ each time
                st_answered += _ask_status(zmq, ctx, eps.status, d)
            if i % 20 == 0:
                time.sleep(0.002)
            if progress is not None and i % 500 == 0:
                progress(i, messages)
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            if dealer.poll(100):
                dealer.recv()
                replies += 1
    finally:
        dealer.close(0)
    return replies, st_answered


def _ask_status(zmq, ctx, endpoint: str, d: bytes) -> int:
    """Send ``d`` to the status endpoint on a fresh REQ socket; 1 if answered within 1000 ms, else 0."""
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.connect(endpoint)
    req.send(d)
    answered = 0
    if req.poll(1000):
        req.recv()
        answered = 1
    req.close(0)
    return answered


def dump(rep: dict, path: str | Path | None) -> None:
    if path:
        Path(path).write_text(json.dumps(rep, indent=2, default=str))
