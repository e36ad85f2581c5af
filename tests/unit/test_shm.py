"""The shared-memory frame carrier and message ring (drivers.transport.shm, hilconf.shm)."""
import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from drivers.errors import ConfigError, TransportError
from drivers.transport import TransportConfig, open_transport
from drivers.transport.shm import CAPACITY, UP_RINGS, ShmTransport, shm_path
from gateway.config import load_rig
from hilconf import shm
from tests.unit.test_transport import _roundtrip_all

pytestmark = pytest.mark.skipif(shm.available() is not None, reason=str(shm.available()))


@pytest.fixture
def pair(shm_name):
    m = ShmTransport(shm_name, "master")
    n = ShmTransport(shm_name, "node")
    yield m, n
    n.close()
    m.close()


def test_every_message_round_trips_both_ways(schema, pair):
    m, n = pair
    _roundtrip_all(schema, m, n)
    _roundtrip_all(schema, n, m)
    assert m.recv(0.0) is None and n.recv(0.0) is None      # nobody hears their own frames


def test_a_batch_arrives_whole_and_in_order(pair):
    m, n = pair
    n.send_many([(0x101 + i, bytes([i] * (i % 9))) for i in range(20)])
    got = [m.recv(0.5) for _ in range(20)]
    assert [(f.arbitration_id, f.data) for f in got] == [(0x101 + i, bytes([i] * (i % 9))) for i in range(20)]
    assert m.recv(0.0) is None


def test_bad_frames_are_refused_before_the_ring(pair):
    m, _ = pair
    with pytest.raises(ValueError, match="11-bit"):
        m.send(0x800, b"")
    with pytest.raises(ValueError, match="limit of 8"):
        m.send(0x100, bytes(9))


def test_a_reader_that_fell_behind_is_told_how_many_frames_it_lost(pair):
    m, n = pair
    for i in range(CAPACITY + 10):
        m.send(0x100, (i % 65536).to_bytes(2, "little"))
    first = n.recv(0.1)
    assert first.error is not None and "10 frame(s) lost" in first.error
    rest = [n.recv(0.1) for _ in range(CAPACITY)]
    assert [int.from_bytes(f.data, "little") for f in rest] == list(range(10, CAPACITY + 10))
    assert n.recv(0.0) is None and n.lost == 10


def test_a_node_waits_for_the_master_and_follows_a_restarted_one(shm_name):
    n = ShmTransport(shm_name, "node")                       # no master yet
    assert not n.attached and n.recv(0.05) is None
    m = ShmTransport(shm_name, "master")
    try:
        deadline = time.monotonic() + 3
        while not n.attached and time.monotonic() < deadline:
            n.recv(0.05)
        m.send(0x80, b"\x01")
        assert n.recv(1.0).data == b"\x01"
        m.close()                                            # the gateway restarts
        m = ShmTransport(shm_name, "master")
        got = None
        deadline = time.monotonic() + 5
        while got is None and time.monotonic() < deadline:   # the node re-attaches once idle 0.5 s
            m.send(0x80, b"\x02")
            got = n.recv(0.1)
        assert got is not None and got.data == b"\x02"
    finally:
        n.close()
        m.close()
    assert not os.path.exists(shm_path(shm_name))           # the master removes its segment


def test_at_most_four_node_processes_attach(shm_name):
    m = ShmTransport(shm_name, "master")
    nodes = [ShmTransport(shm_name, "node") for _ in range(UP_RINGS)]
    try:
        with pytest.raises(TransportError, match="up rings are taken"):
            ShmTransport(shm_name, "node")
        for i, n in enumerate(nodes):                         # each has its own ring to the master
            n.send(0x100 + i, b"")
        assert sorted(m.recv(0.5).arbitration_id for _ in nodes) == [0x100 + i for i in range(UP_RINGS)]
    finally:
        for n in nodes:
            n.close()
        m.close()


def test_a_frame_from_another_process_wakes_a_sleeping_reader(shm_name):
    """With no spin, the receive sleeps on the futex; the other process's frame wakes it. The node
    says when it is attached (a frame sent before that is not for it): on a loaded machine its
    start took longer than any fixed wait (a flake, fixed by the handshake)."""
    import select
    m = ShmTransport(shm_name, "master", spin_us=0)
    code = textwrap.dedent(f"""
        import sys, time
        from drivers.transport.shm import ShmTransport
        n = ShmTransport({shm_name!r}, "node", spin_us=0, attach_timeout_s=30)
        print("ATTACHED", flush=True)
        f = n.recv(10.0)
        time.sleep(0.2)
        n.send(0x181, f.data[::-1])
        time.sleep(0.2)
        n.close()
    """)
    p = subprocess.Popen([sys.executable, "-c", code], cwd=os.getcwd(), stdout=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([p.stdout], [], [], 60.0)
        assert ready and p.stdout.readline().strip() == "ATTACHED"
        time.sleep(0.2)                      # the node is asleep in its receive
        m.send(0x80, b"\x01\x02")
        t0 = time.monotonic()
        f = m.recv(5.0)
        assert f is not None and f.arbitration_id == 0x181 and f.data == b"\x02\x01"
        assert time.monotonic() - t0 < 2.0
    finally:
        p.wait(20)
        m.close()
    assert p.returncode == 0


def test_rig_files_choose_the_carrier(shm_name, monkeypatch):
    r = load_rig("fef-virtual", [f'transport.name="{shm_name}"'])
    assert r.transport.describe() == {"carrier": "shm", "name": shm_name, "bitrate": 1_000_000}
    with open_transport(r.transport) as t:
        assert t.description == f"shm:master:{shm_name}" and t.spin_ns == 300_000      # the gateway's spin
        with open_transport(r.transport, "node") as n:
            n.recv(0.001)
            assert n.spin_ns == 300_000                          # a node at normal priority: as long
            monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_FIFO)
            n.recv(0.001)
            assert n.spin_ns == 300_000                          # (the policy is read once a second)
            n._policy_at_ns = 0
            n.recv(0.001)
            assert n.spin_ns == 50_000                           # realtime: it leaves its core idle time
            t.recv(0.001)
            assert t.spin_ns == 300_000                          # (the gateway's own core: it keeps its spin)
    with open_transport(load_rig("fef-virtual", [f'transport.name="{shm_name}"', "transport.spin_us=120"]).transport) as t:
        assert t.spin_ns == 120_000                              # a rig's spin_us: every reader
    with pytest.raises(ConfigError, match="letters, digits"):
        load_rig("fef-virtual", ['transport.name="a/b"'])
    assert TransportConfig().carrier == "can"


# ------------------------------------------------------------------------------ the message ring
@pytest.fixture
def ring(shm_name):
    size = shm.MessageRing.size(4, 64)
    seg = shm.Segment(shm_path(shm_name), size, create=True)
    futex = shm.Futex()
    w, r = shm.MessageRing(seg, 0, 4, 64, futex), shm.MessageRing(seg, 0, 4, 64, futex)
    yield w, r
    seg.close()


def test_messages_arrive_in_order_and_too_big_ones_are_refused(ring):
    w, r = ring
    assert r.read() is None
    assert w.write(b"a") and w.write(b"bc") and not w.write(bytes(61)) and w.write(bytes(60))
    assert [r.read(), r.read(), r.read(), r.read()] == [b"a", b"bc", bytes(60), None]


def test_a_reader_more_than_the_ring_behind_loses_the_oldest(ring):
    w, r = ring
    for i in range(7):
        w.write(bytes([i]))
    assert [r.read() for _ in range(5)] == [b"\x03", b"\x04", b"\x05", b"\x06", None] and r.lost == 3


def test_wait_times_out_and_wakes(ring):
    w, r = ring
    t0 = time.monotonic()
    assert not r.wait(0.05, 0)                                  # nothing came: False after the time-out
    assert 0.04 < time.monotonic() - t0 < 1.0
    threading.Timer(0.1, lambda: w.write(b"x")).start()
    t0 = time.monotonic()
    assert r.wait(2.0, 0) and r.read() == b"x"                  # futex sleep, woken by the write
    assert time.monotonic() - t0 < 1.0
    seen = []
    assert r.wait(0.5, 10_000, also=lambda: seen.append(1) or True) and seen   # another source ends it


def test_a_master_closing_late_leaves_a_newer_masters_segment(shm_name):
    old = ShmTransport(shm_name, "master")
    new = ShmTransport(shm_name, "master")          # replaced it (a restarted gateway)
    old.close()
    assert os.path.exists(shm_path(shm_name))
    n = ShmTransport(shm_name, "node")
    try:
        new.send(0x80, b"\x07")
        assert n.recv(1.0).data == b"\x07"
    finally:
        n.close()
        new.close()
    assert not os.path.exists(shm_path(shm_name))


def test_the_segments_of_a_dead_gateway_are_reaped_and_a_live_ones_kept(shm_name):
    from drivers.transport.shm import reap_stale
    dead = shm_name + "-dead"
    pid = os.fork()
    if pid == 0:                                      # a gateway that dies without closing
        ShmTransport(dead, "master")
        ShmTransport(dead, "node")                    # its node's lock files
        lane = shm.Segment(f"/dev/shm/hil-lane-x-{os.getpid()}-1", 4096, create=True)
        assert lane
        os._exit(0)
    os.waitpid(pid, 0)
    live = ShmTransport(shm_name, "master")
    try:
        assert os.path.exists(shm_path(dead)) and os.path.exists(shm_path(dead) + ".up0")
        removed = reap_stale()
        assert shm_path(dead) in removed and shm_path(dead) + ".up0" in removed
        assert f"/dev/shm/hil-lane-x-{pid}-1" in removed
        assert not os.path.exists(shm_path(dead)) and os.path.exists(shm_path(shm_name))
    finally:
        live.close()
