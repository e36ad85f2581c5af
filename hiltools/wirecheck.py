"""``hil wire``: look at a rig's bus through the drivers, and a two-process self-test of the wire.

``hil wire listen`` decodes what is on a rig's bus (like candump with the DBC, but through the
drivers, in engineering units) and reports what was rejected and why.

``hil wire selftest`` starts a scripted node in a second process on a private udp_multicast
group. On every SYNC it answers CNC_ENCODER counts of a known trajectory, and now and then a bad
frame of each kind (unknown id, wrong length, out-of-range value, a datagram that is no CAN
frame). The first process decodes through the CNC drivers and checks every position, velocity,
rejection count and the last good values. It is what ``make demo`` runs until the virtual rigs
and the gateway exist: it shows the wire end to end, across processes, in about a second.
"""
from __future__ import annotations

import json
import logging
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

from drivers.schema import load_schema
from drivers.transport import TransportConfig, can_standin, open_transport
from drivers.transport.base import Frame
from gateway.config import load_rig

#: the self-test's dispatcher logs here, at ERROR and above only: the rejections of the frames it
#: injects are checked and printed as counts, not warned about on a PASS
_INJECTED = logging.getLogger("hiltools.wirecheck.injected")
_INJECTED.setLevel(logging.ERROR)

#: Samples at which the scripted node injects each kind of bad frame (after its good frame).
INJECT = {"unknown_id": 17, "bad_length": 29, "out_of_range": 41, "undecodable": 53}
VEL_COUNTS_PER_SAMPLE = 74              # 7.955 mm/s at 0.1075 um/count and 1 ms: near Paper I's 8 mm/s
START_COUNTS = 2**31 - 74 * 100         # the x counter wraps past +2**31 at sample 100


def expected_counts(k: int) -> tuple[int, int]:
    x = START_COUNTS + VEL_COUNTS_PER_SAMPLE * k
    x = ((x + 2**31) % 2**32) - 2**31
    y = -5_000 - 3 * k
    return x, y


def scripted_node(group: str, port: int, samples: int) -> int:
    """The node side: answer SYNCs for ``samples`` samples, then exit."""
    schema = load_schema()
    cfg = TransportConfig("can", "udp_multicast", group, port, "127.0.0.1")
    bus = open_transport(cfg, role="node")
    enc, dyn, sync = schema.message("CNC_ENCODER"), schema.message("DYNAMOMETER"), schema.message("SYNC")
    answered = 0
    deadline = time.monotonic() + 30.0
    raw = None
    try:
        print("READY", flush=True)
        while answered < samples and time.monotonic() < deadline:
            f = bus.recv(0.5)
            if f is None or f.error or f.arbitration_id != sync.frame_id:
                continue
            (counter,) = sync.decode(f.data)
            k = answered  # the node's own sample count; counter carries k & 0xFF
            if counter != (k & 0xFF):
                print(f"SYNC counter {counter} != {k & 0xFF}", file=sys.stderr)
            bus.send(enc.frame_id, enc.encode_raw(expected_counts(k)))
            bus.send(dyn.frame_id, dyn.encode((1.0, -2.0, 0.5)))
            if k == INJECT["unknown_id"]:
                bus.send(0x3FF, b"\x00\x01")
            elif k == INJECT["bad_length"]:
                bus.send(enc.frame_id, b"\x01\x02\x03")
            elif k == INJECT["out_of_range"]:
                bus.send(dyn.frame_id, (30_000).to_bytes(2, "little", signed=True) + bytes(4))  # f_x = 300 N > 250 N
            elif k == INJECT["undecodable"]:
                raw = raw or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
                raw.sendto(b"not a packed CAN frame", (group, port))
            answered += 1
    finally:
        bus.close()
    return 0 if answered == samples else 1


def selftest(samples: int = 500, timeout_s: float = 20.0) -> dict:
    """Run the two-process wire self-test; returns the figures and ``ok``."""

    group = f"239.74.{random.randint(170, 250)}.{random.randint(1, 250)}"
    port = random.randint(45000, 55000)
    rig = load_rig("cnc-virtual", can_standin(group, port))
    schema = load_schema()
    ds = rig.drivers.build(schema)
    ds.dispatcher.log = _INJECTED            # the bad frames it injects are expected: counted, not logged
    bus = open_transport(rig.transport)
    proc = subprocess.Popen([sys.executable, "-m", "hiltools.wirecheck", "--group", group,
                             "--port", str(port), "--samples", str(samples)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        line = proc.stdout.readline()
        if line.strip() != "READY":
            raise RuntimeError(f"scripted node did not start: {line!r} {proc.stderr.read()}")
        x, y, forces = ds.inputs["x"], ds.inputs["y"], ds.inputs["forces"]
        t0 = time.perf_counter()
        k, errors = _lockstep(ds, bus, x, y, samples, time.monotonic() + timeout_s)
        time.sleep(0.05)
        ds.dispatcher.poll(bus, k - 1)
        wall = time.perf_counter() - t0
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        bus.close()
    return _selftest_result(ds.dispatcher.rejections(), x, forces, samples, k, wall, errors, proc.returncode)


def _lockstep(ds, bus, x, y, samples: int, deadline: float) -> tuple[int, list[str]]:
    """Run ``samples`` lockstep samples against the scripted node until ``deadline`` (monotonic, s);
    ``(samples run, count mismatches)`` (``x``, ``y``: the encoder drivers)."""
    errors = []
    k = 0
    while k < samples and time.monotonic() < deadline:
        sid, data = ds.sync_frame(k)
        bus.send(sid, data)
        for fid, payload in ds.command_frames({"u_x": 1.0, "u_y": -1.0}):
            bus.send(fid, payload)
        # lockstep: wait for this sample's encoder frame (resend SYNC(0) until the node has joined)
        t_wait = time.monotonic()
        while x.last_k != k and time.monotonic() < deadline:
            f = bus.recv(0.05)
            if f is not None:
                ds.dispatcher.dispatch(f, k)
            elif k == 0 and time.monotonic() - t_wait > 0.2:
                bus.send(sid, data)
                t_wait = time.monotonic()
        ds.dispatcher.poll(bus, k)
        ex, ey = expected_counts(k)
        if x.counts != ex or y.counts != ey:
            errors.append(f"sample {k}: counts {x.counts},{y.counts} != {ex},{ey}")
        k += 1
    return k, errors


def _selftest_result(rej: dict, x, forces, samples: int, k: int, wall: float, errors: list[str], node_exit) -> dict:
    """The self-test's figures (mm, mm/s, N, s) against what the scripted node sent, and ``ok``."""
    v_expected = VEL_COUNTS_PER_SAMPLE * 1.075e-4 / 1e-3
    pos_expected = (START_COUNTS + VEL_COUNTS_PER_SAMPLE * (samples - 1)) * 1.075e-4
    want = {"bus": {"unknown_id": 1, "undecodable": 1}, "x": {"bad_length": 1}, "y": {"bad_length": 1},
            "forces": {"out_of_range": 1}}
    res = {
        "samples": k,
        "wall_s": round(wall, 3),
        "x_position_mm": round(x.position_mm, 6),
        "x_position_expected_mm": round(pos_expected, 6),
        "x_velocity_mm_s": round(x.velocity_mm_s, 6),
        "x_velocity_expected_mm_s": round(v_expected, 6),
        "x_wraps": x.wraps,
        "forces_N": forces.forces_N,
        "rejected": rej,
        "rejected_expected": want,
        "count_mismatches": len(errors),
        "node_exit": node_exit,
    }
    res["ok"] = (k == samples and not errors and rej == want and x.wraps == 1 and node_exit == 0
                 and abs(x.position_mm - pos_expected) < 1e-6 and abs(x.velocity_mm_s - v_expected) < 1e-9
                 and forces.forces_N == (1.0, -2.0, 0.5))
    if errors:
        res["first_mismatch"] = errors[0]
    return res


class SyncCounter:
    """The sample a listener is in, from the SYNC frames on the bus: each carries ``k mod 256``, so
    a jump of more than one is a slot the gateway's clock skipped (counted, and the sample count
    moves past it, as the gateway's does), not one SYNC later. A SYNC(0) again while still at the
    first sample is the join's (the gateway repeats SYNC(0) until its nodes answer), not 256 samples."""

    def __init__(self):
        self.k: int | None = None       # None: no SYNC seen yet
        self.syncs = 0
        self.skipped = 0

    def sync(self, counter: int) -> int:
        self.syncs += 1
        if self.k is None:
            self.k = 0
        elif not (self.k == 0 and counter == 0):
            step = (counter - self.k) % 256 or 256
            self.skipped += step - 1
            self.k += step
        return self.k


def listen(rig_name: str, overrides, duration_s: float) -> dict:

    rig = load_rig(rig_name, overrides)
    ds = rig.drivers.build(load_schema())
    bus = open_transport(rig.transport)
    clock = SyncCounter()
    sync_id = load_schema().message("SYNC").frame_id
    frames = 0
    try:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            f = bus.recv(0.1)
            if f is None:
                continue
            frames += 1
            if f.arbitration_id == sync_id and f.error is None and len(f.data) == 1:
                clock.sync(f.data[0])       # follow the bus's own sample clock
                continue
            ds.dispatcher.dispatch(f, clock.k or 0)
    finally:
        bus.close()
    k = clock.k or 0
    out = {"rig": rig.name, "transport": rig.transport.describe(), "frames": frames, "syncs": clock.syncs,
           "samples": 0 if clock.k is None else k + 1, "skipped_slots": clock.skipped}
    out.update(ds.status(k))
    return out


def replay(log_path: str, rig_name: str, overrides=(), every: int = 1) -> dict:
    """Decode a bus log (``hil gateway --bus-log``, or candump -L / .asc / .blf from a real rig's
    bus) through the rig's drivers, as the gateway did: samples follow the SYNC frames (the
    counter is k mod 256; a jump is a skipped slot), the answers before the loop's SYNC(0) are
    the join's (dispatched at k = 0, as the gateway does), and each sample's row holds the inputs
    in engineering units and the commands the gateway sent in it (volts, decoded from its DAC
    frames; the safe values sent at shutdown are not a sample's). ``every``: keep every N-th sample's row (the counts cover all of them)."""
    import can


    path = Path(log_path)
    if not path.is_file():
        raise RuntimeError(f"bus log {log_path!r} does not exist")
    if every < 1:
        raise RuntimeError(f"--every {every}: must be at least 1 (every N-th sample)")
    rig = load_rig(rig_name, list(overrides))
    schema = load_schema()
    ds = rig.drivers.build(schema)
    sync_id = schema.message("SYNC").frame_id
    try:
        msgs = list(can.LogReader(str(path)))
    except (ValueError, OSError) as exc:       # (an unknown extension, an unreadable file)
        raise RuntimeError(f"bus log {log_path!r} cannot be read: {exc}") from None
    first_loop, sync_set = _loop_syncs(msgs, sync_id, log_path)
    names = [n for d in ds.inputs.values() for n, _u in d.sample_signals()]
    rows, n_rows, clock = _replay_samples(ds, msgs, sync_id, first_loop, sync_set, names, every)
    return {"rig": rig.name, "log": str(path), "frames": len(msgs), "samples": n_rows, "skipped_slots": clock.skipped,
            "signals": names, "outputs": [f"{d}_V" for d in ds.dacs], "every": every, "rows": rows,
            "rejected": ds.dispatcher.rejections(), "drivers": ds.status(clock.k or 0)["inputs"]}


def _loop_syncs(msgs: list, sync_id: int, log_path: str) -> tuple[int, set]:
    """The index of the loop's SYNC(0) in ``msgs`` (the last SYNC(0) before the first other SYNC),
    and the indices of every SYNC; a log without one is refused."""
    syncs = [i for i, m in enumerate(msgs) if m.arbitration_id == sync_id and not m.is_error_frame and len(m.data) == 1]
    if not syncs:
        raise RuntimeError(f"bus log {log_path!r} holds {len(msgs)} frames and no SYNC ({sync_id:#x}): "
                           "not a log of this schema's bus")
    first_loop = syncs[0]                      # the loop's SYNC(0): the last SYNC(0) before the first other SYNC
    for i in syncs:
        if msgs[i].data[0] != 0:
            break
        first_loop = i
    return first_loop, set(syncs)


def _replay_samples(ds, msgs: list, sync_id: int, first_loop: int, sync_set: set, names: list, every: int) -> tuple:
    """Dispatch the logged frames sample by sample (samples follow the SYNCs from ``first_loop``);
    ``(rows kept, samples, the SyncCounter)``, a row's ``t_s`` in s since the log's first frame."""
    banks = {b.frame_id: b for b in ds.banks}
    sent = set(ds.sent_ids())
    inputs = list(ds.inputs.values())
    rows, t0, n_rows = [], msgs[0].timestamp, 0
    clock = SyncCounter()
    cmd: dict = {}

    def emit():
        nonlocal n_rows
        n_rows += 1
        if clock.k % every == 0:
            vals = [None if d.last_k is None else v for d in inputs for v in d.sample_values()]
            rows.append({"k": clock.k, "t_s": round(msgs[i_sync].timestamp - t0, 6), **dict(zip(names, vals)), **cmd})

    i_sync = first_loop
    for i, m in enumerate(msgs):
        if m.arbitration_id == sync_id and i >= first_loop and i in sync_set:
            if clock.k is not None:
                emit()
            else:
                ds.dispatcher.answer_once_per_sample()
            clock.sync(m.data[0])
            i_sync, cmd = i, {}
            continue
        if m.arbitration_id in banks and not m.is_rx:
            _take_command(banks[m.arbitration_id], m, cmd)
            continue
        if not m.is_rx and m.arbitration_id in sent:
            continue                           # the gateway's own frames (SYNC of the join, the program start)
        f = Frame(m.arbitration_id, bytes(m.data), m.timestamp, m.is_extended_id,
                  "CAN error frame" if m.is_error_frame else None)
        ds.dispatcher.dispatch(f, clock.k or 0)
    if clock.k is not None:
        emit()
    return rows, n_rows, clock


def _take_command(b, m, cmd: dict) -> None:
    """Add DAC bank ``b``'s command in frame ``m`` to the sample's ``cmd`` (``<dac>_V``: volts), the first one only."""
    if b.dacs[0].name + "_V" in cmd:
        return                                 # one command per bank and sample; more: the shutdown's safe values
    try:
        cmd.update({f"{d.name}_V": code * d.volts_per_code
                    for d, code in zip(b.dacs, b.codec.decode_raw(bytes(m.data)))})
    except Exception:
        pass


def print_json(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))


def _main() -> int:
    """``python -m hiltools.wirecheck --group G --port P --samples N``: the self-test's scripted node."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m hiltools.wirecheck", description="the wire self-test's scripted node")
    ap.add_argument("--group", required=True)
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--samples", type=int, required=True)
    a = ap.parse_args()
    return scripted_node(a.group, a.port, a.samples)


if __name__ == "__main__":
    sys.exit(_main())
