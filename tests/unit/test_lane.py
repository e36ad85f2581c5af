"""The controller link's shared-memory lane, both ends in one process (gateway.link, hillink.protocol)."""
import os
import threading
import time

import pytest
import zmq

from gateway.link import ControllerLink as GatewayLink
from hillink.protocol import GatewayClient, GatewayError, pack
from hilconf import shm
from tests.unit.inprocess import RIG

pytestmark = pytest.mark.skipif(shm.available() is not None, reason=str(shm.available()))


@pytest.fixture
def ends(tmp_path):
    ep = f"ipc://{tmp_path}/control"
    events = []
    gw = GatewayLink(zmq.Context.instance(), RIG.output_names, RIG, f"ipc://{tmp_path}/observe",
                     lambda k, kind, detail: events.append((k, kind, detail)), lambda: 0)
    gw.bind(ep)
    stop = threading.Event()

    def serve():                                  # the gateway answers hellos while the client connects
        while not stop.is_set() and gw.slot is None:
            gw.service(0.01)
    t = threading.Thread(target=serve, daemon=True)
    t.start()
    yield gw, ep, events
    stop.set()
    t.join(2)
    gw.close()


def _connect(gw, ep, **kw):
    c = GatewayClient(ep, "lane-test", **kw)
    c.connect(5.0)
    deadline = time.monotonic() + 2
    while gw.slot is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return c


def test_samples_and_commands_go_through_the_lane_and_refusals_come_back_through_it(ends):
    gw, ep, _ = ends
    c = _connect(gw, ep)
    try:
        assert c.lane is not None and gw.slot.lane is not None and os.path.exists(c.lane.path)
        gw.publish({"type": "sample", "k": 0, "t": 0.0, "x": [0.5, -0.5], "faults": [], "a": [0.0, 0.0]})
        s = c.next_sample(2.0)
        assert s.k == 0 and s["x_mm"] == 0.5
        c.send_command(1, [0.0, 0.0])                 # the wrong sample: refused, through the lane
        gw.service(0.5, k=0)
        assert gw.command is None and gw.slot.refused == 1
        assert c.next_sample(0.3) is None and c.errors and "answers sample 1" in c.errors[0]["reason"]
        c.send_command(0, [1.5, -2.5])
        deadline = time.monotonic() + 2
        while gw.command is None and time.monotonic() < deadline:
            gw.service(0.1, k=0)
        assert gw.command == [1.5, -2.5]
        c.send_raw(pack({"type": "command", "k": 0, "u": [0.0]}))   # over the socket: answered over it
        for _ in range(20):
            gw.service(0.05, k=0)
        reply = c.recv_raw(2.0)
        assert reply is not None and reply["type"] == "error" and "already commanded" in reply["reason"]
    finally:
        path = c.lane.path
        c.close()
    for _ in range(20):                                # its bye: the lane goes with the slot
        gw.service(0.05)
    assert gw.slot is None and not os.path.exists(path)


def test_a_controller_without_a_lane_is_served_over_the_socket(ends):
    gw, ep, _ = ends
    c = _connect(gw, ep, lane=False)
    try:
        assert c.lane is None and gw.slot.lane is None
        gw.publish({"type": "sample", "k": 3, "t": 0.003, "x": [0.0, 0.0], "faults": [], "a": [0.0, 0.0]})
        assert c.next_sample(2.0).k == 3
        c.send_command(3, [0.25, 0.0])
        deadline = time.monotonic() + 2
        while gw.command is None and time.monotonic() < deadline:
            gw.service(0.1, k=3)
        assert gw.command == [0.25, 0.0]
    finally:
        c.close()


def test_the_welcome_tells_the_controller_how_long_its_end_of_the_lane_spins(ends):
    """transport.wait = "spin" (the gateway sets lane_spin_us): both ends of the lane never sleep;
    by default both spin LANE_SPIN_US, then sleep."""
    from hillink.protocol import LANE_SPIN_ALWAYS_US, LANE_SPIN_US
    gw, ep, _ = ends
    gw.lane_spin_us = LANE_SPIN_ALWAYS_US
    c = _connect(gw, ep)
    try:
        assert gw.slot.lane.spin_ns == c.lane.spin_ns == int(LANE_SPIN_ALWAYS_US * 1000)
        gw.publish({"type": "sample", "k": 0, "t": 0.0, "x": [0.5, -0.5], "faults": [], "a": [0.0, 0.0]})
        assert c.next_sample(2.0).k == 0              # a spinning wait still ends when the sample is there
        t0 = time.monotonic()
        assert c.next_sample(0.05) is None            # ... and at its time-out when none comes
        assert time.monotonic() - t0 < 0.5
        with pytest.raises(GatewayError, match="lane_spin_us"):
            c._attach_lane(c.lane.path, "forever")
    finally:
        c.close()
    assert LANE_SPIN_US == 300.0


def test_a_late_command_is_refused_with_code_late_and_counted_apart(ends):
    """A command answering a sample the gateway already served: ``code: "late"``; the runner's
    words say so from the count, not from the refusal's text."""
    from controllers.runner import describe
    gw, ep, _ = ends
    c = _connect(gw, ep)
    try:
        gw.publish({"type": "sample", "k": 5, "t": 0.005, "x": [0.0, 0.0], "faults": [], "a": [0.0, 0.0]})
        assert c.next_sample(2.0).k == 5
        c.send_command(4, [0.0, 0.0])                 # late: the gateway serves 5
        c.send_command(6, [0.0, 0.0])                 # early: not late, another refusal
        for _ in range(20):
            gw.service(0.05, k=5)
        assert c.next_sample(0.5) is None
        assert c.refusals == 2 and c.late_refusals == 1
        assert [e.get("code") for e in c.errors] == ["late", None]
        assert c.first_error["reason"].endswith("it answers sample 6, the gateway is serving sample 5")
    finally:
        c.close()
    words = describe({"controller": "pid", "samples": 10, "refusals": 2, "late_refusals": 1,
                      "first_refusal": c.first_error["reason"]})
    assert "1 of its commands refused by the gateway as late" in words and "1 other refusal(s)" in words
    assert describe({"controller": "pid", "samples": 10, "refusals": 0, "late_refusals": 0}).endswith("every command taken")
