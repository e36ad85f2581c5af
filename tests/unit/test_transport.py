import random
import subprocess
import sys
import textwrap
import time

import pytest

from drivers.transport import CanTransport, TransportConfig, ZmqTransport, open_transport
from tests.conftest import random_values


def _recv(t, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        f = t.recv(0.05)
        if f is not None:
            return f
    return None


def _roundtrip_all(schema, tx, rx):
    rng = random.Random(7)
    for codec in schema.messages:
        for _ in range(3):
            values = random_values(codec, rng)
            tx.send(codec.frame_id, codec.encode(values))
            f = _recv(rx)
            assert f is not None, f"{codec.name} not received on {rx}"
            assert f.error is None and f.arbitration_id == codec.frame_id
            got = schema.decode(f.arbitration_id, f.data)[1]
            assert got == pytest.approx(tuple(values)), codec.name


def test_every_message_round_trips_on_python_can_virtual(schema):
    a = CanTransport("virtual", "hil-test-rt")
    b = CanTransport("virtual", "hil-test-rt")
    with a, b:
        _roundtrip_all(schema, a, b)
        assert a.recv(0.0) is None                         # virtual does not echo our own frames


def test_every_message_round_trips_on_udp_multicast(schema, mcast):
    group, port = mcast
    cfg = TransportConfig("can", "udp_multicast", group, port, "127.0.0.1")
    with open_transport(cfg) as a, open_transport(cfg) as b:
        _roundtrip_all(schema, a, b)
        time.sleep(0.05)
        assert a.recv(0.05) is None                        # own frames handed back are filtered


def wait_both(a, b, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if a.poll_ready() & b.poll_ready():
            return True
        time.sleep(0.002)
    return False


def test_every_message_round_trips_on_zeromq(schema, zmq_endpoints):
    down, up = zmq_endpoints
    with ZmqTransport(down, up, "master") as gw, ZmqTransport(down, up, "node") as node:
        assert wait_both(gw, node)
        _roundtrip_all(schema, gw, node)                   # gateway -> node
        _roundtrip_all(schema, node, gw)                   # node -> gateway


def test_send_refuses_what_classic_can_cannot_carry():
    with CanTransport("virtual", "hil-test-limits") as t:
        with pytest.raises(ValueError, match="11-bit"):
            t.send(0x800, b"")
        with pytest.raises(ValueError, match="8"):
            t.send(0x100, bytes(9))


def test_zeromq_endpoints_are_checked_at_load():
    from drivers.config import Section
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match="all interfaces"):
        TransportConfig.from_section(Section({"carrier": "zmq", "down": "tcp://*:5555", "up": "ipc:///tmp/x"}, "transport"))
    with pytest.raises(ConfigError, match="transport.up"):
        TransportConfig.from_section(Section({"carrier": "zmq", "down": "ipc:///tmp/a", "up": "http://x"}, "transport"))


def test_bad_transport_is_a_transport_error():
    from drivers.errors import TransportError
    with pytest.raises(TransportError, match="no_such_interface"):
        CanTransport("no_such_interface", "x")


def test_a_socketcan_bus_that_cannot_open_says_what_to_try():
    """No SocketCAN here (this kernel has none, as many VMs): the error names the likely cause and
    the commands that bring an interface up, and that a virtual rig needs no hardware."""
    from drivers.errors import TransportError
    with pytest.raises(TransportError) as e:
        CanTransport("socketcan", "can7")
    msg = str(e.value)
    assert msg.startswith("cannot open CAN bus can:socketcan:can7: ")
    assert "sudo ip link set can7 type can bitrate 1000000" in msg and "`sudo ip link set can7 up`" in msg
    assert "A virtual rig, `--rig cnc-virtual`, needs no hardware" in msg
    assert ("no SocketCAN" in msg) or ("no interface can7" in msg) or ("is can7 up" in msg)


SENDER = textwrap.dedent('''
    import sys, time
    from drivers.schema import load_schema
    from drivers.transport import TransportConfig, open_transport
    group, port = sys.argv[1], int(sys.argv[2])
    s = load_schema()
    t = open_transport(TransportConfig("can", "udp_multicast", group, port, "127.0.0.1"))
    enc = s.message("CNC_ENCODER")
    print("READY", flush=True)
    sys.stdin.readline()                          # wait until the receiver listens
    for k in range(20):
        t.send(enc.frame_id, enc.encode((1000 * k - 2**31, -7 * k)))
        time.sleep(0.002)
    t.close()
''')


def test_a_frame_sent_by_another_process_over_udp_multicast_is_decoded(schema, mcast):
    group, port = mcast
    rx = open_transport(TransportConfig("can", "udp_multicast", group, port, "127.0.0.1"))
    p = subprocess.Popen([sys.executable, "-c", SENDER, group, str(port)], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "READY"
        p.stdin.write("go\n")
        p.stdin.flush()
        got = []
        end = time.monotonic() + 5
        while len(got) < 20 and time.monotonic() < end:
            f = rx.recv(0.1)
            if f is not None:
                got.append(schema.decode(f.arbitration_id, f.data)[1])
        assert got == [(1000 * k - 2**31, -7 * k) for k in range(20)]
        assert p.wait(5) == 0
    finally:
        rx.close()
        if p.poll() is None:
            p.kill()


def test_a_batch_travels_as_one_zeromq_message_and_arrives_as_frames(zmq_endpoints):
    down, up = zmq_endpoints
    master = ZmqTransport(down, up, role="master")
    node = ZmqTransport(down, up, role="node")
    with master, node:
        assert wait_both(master, node)
        node.send_many([(0x181, b"\x01\x02"), (0x182, b""), (0x704, bytes(4))])
        got = [_recv(master) for _ in range(3)]
        assert [(f.arbitration_id, f.data, f.error) for f in got] == [
            (0x181, b"\x01\x02", None), (0x182, b"", None), (0x704, bytes(4), None)]
        node.send_raw_parts([b"\x00\x00\x01\x81", b"\x01", b"\x00\x00\x01"])      # an odd part count
        bad = _recv(master)
        assert bad.error is not None and "3 parts" in bad.error


@pytest.mark.parametrize("ext", [".log", ".asc", ".blf"])
def test_the_bus_log_keeps_every_frame_sent_and_received(tmp_path, ext):
    """LoggedTransport (``--bus-log``): the frames in order, direction marked, written by
    python-can's writer for the extension and read back by its LogReader."""
    import can

    from drivers.transport.buslog import BusLog, LoggedTransport
    path = tmp_path / f"bus{ext}"
    log = BusLog(path, "can0")
    a = LoggedTransport(CanTransport("virtual", f"hil-buslog{ext}"), log)
    b = CanTransport("virtual", f"hil-buslog{ext}")
    with a, b:
        a.send(0x080, b"\x07")
        b.send(0x181, bytes(range(8)))
        assert _recv(a) is not None
        a.send_many([(0x101, b"\x01\x02\x03\x04"), (0x102, b"\xff\x7f")])
        assert log.frames == 0                           # nothing written on the sample path
        log.flush()
        assert log.frames == 4
    got = [(m.arbitration_id, bytes(m.data), m.is_rx) for m in can.LogReader(str(path))]
    assert got == [(0x080, b"\x07", False), (0x181, bytes(range(8)), True),
                   (0x101, b"\x01\x02\x03\x04", False), (0x102, b"\xff\x7f", False)]


def test_a_bus_log_of_no_known_format_is_refused_before_anything_opens(tmp_path):
    from drivers.transport.buslog import BusLogError, check_path
    with pytest.raises(BusLogError, match=r"'\.txt' names no format; allowed: \.log"):
        check_path(tmp_path / "bus.txt")
    with pytest.raises(BusLogError, match="does not exist"):
        check_path(tmp_path / "missing" / "bus.log")
    r = subprocess.run([sys.executable, "-m", "hiltools", "gateway", "--rig", "cnc-virtual", "--mode", "lockstep",
                        "--bus-log", str(tmp_path / "bus.csv"), "--duration", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "names no format" in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []
