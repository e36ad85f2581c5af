"""The gateway's end of the controller link in one process: bounded work per sample whatever a
client sends, a controller the watchdog lost says hello again, a controller that fails says so."""
import threading
import time

import pytest
import zmq

from gateway.link import MESSAGES_PER_SERVICE, STRANGER_MESSAGES_PER_SAMPLE, STRANGER_REPLIES, ControllerLink
from hillink.protocol import GatewayClient, GatewayError, OutputInfo, RigInfo, SignalInfo, pack, unpack

RIG = RigInfo("link-test", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"),),
              (OutputInfo("u_x", "V", -10, 10, 0), OutputInfo("u_y", "V", -10, 10, 0)))


@pytest.fixture
def link(tmp_path):
    events, failures = [], []
    ctx = zmq.Context()
    ln = ControllerLink(ctx, ("u_x", "u_y"), RIG, "ipc://unused", lambda k, kind, d: events.append((k, kind, d)),
                        lambda: 0, failed=lambda k, d: failures.append((k, d)))
    ep = f"ipc://{tmp_path}/control"
    ln.bind(ep)
    ln.events, ln.failures, ln.endpoint, ln.ctx = events, failures, ep, ctx
    yield ln
    ln.close()
    ctx.destroy(0)


def dealer(link) -> zmq.Socket:
    s = link.ctx.socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.SNDHWM, 0)
    s.connect(link.endpoint)
    return s


def serve(link, until, k=0, timeout_s=5.0) -> int:
    """Call ``service`` until ``until()``; how many calls it took."""
    end = time.monotonic() + timeout_s
    n = 0
    while not until():
        assert time.monotonic() < end, "the link never got there"
        link.service(0.001, k)
        n += 1
    return n


def test_a_flooding_stranger_costs_bounded_work_per_service_and_few_replies(link):
    """50 000 commands from a connection that never said hello, queued before the loop looks: a
    ``service`` reads at most MESSAGES_PER_SERVICE of them, a sample handles (unpacks, refuses) at
    most STRANGER_MESSAGES_PER_SAMPLE and drops the rest unread, and the stranger gets
    STRANGER_REPLIES refusals a second, the rest counted unanswered."""
    flood = dealer(link)
    cmd = pack({"type": "command", "k": 1, "u": [9, 9]})
    for _ in range(50_000):
        flood.send(cmd)
    time.sleep(0.3)                                         # (in the gateway's queue by now)
    handled, read = [], []
    t0 = time.monotonic()
    for k in range(100):
        link.publish({"type": "sample", "k": k})            # (no controller: nothing is sent)
        before = link.refused_messages
        got, n, until = 0, 0, time.monotonic() + 1.0
        # three services a sample, and more while fewer than a sample's 8 have come: ZeroMQ's I/O
        # thread refills the gateway's queue as it is read, and on a loaded host it lags (a fixed
        # three services once found the queue short in 78 of 100 samples: the test, not the link)
        while n < 3 or (got < STRANGER_MESSAGES_PER_SAMPLE and time.monotonic() < until):
            seen = link.refused_messages + link.unread_messages
            link.service(0.0, k)
            read.append(link.refused_messages + link.unread_messages - seen)
            got += read[-1]
            n += 1
        handled.append((link.refused_messages - before, got))
    elapsed = time.monotonic() - t0
    # a service reads at most its 64 (ZeroMQ's I/O thread refills the gateway's queue as it is read:
    # on a loaded host a service may find fewer waiting, so the counts are checked against what
    # each sample read, not assumed); a sample handles the first 8 it read, the rest unread
    assert max(read) == MESSAGES_PER_SERVICE and all(r <= MESSAGES_PER_SERVICE for r in read)
    assert all(h == min(STRANGER_MESSAGES_PER_SAMPLE, got) for h, got in handled), handled
    assert all(h == STRANGER_MESSAGES_PER_SAMPLE for h, _ in handled), handled     # (50 000 queued: every sample full)
    replies = 0
    while flood.poll(100):
        assert unpack(flood.recv())["type"] == "error"
        replies += 1
    windows = int(elapsed) + 1
    assert 1 <= replies <= STRANGER_REPLIES * windows
    assert link.refused_messages == sum(h for h, _ in handled)
    assert link.refused_messages + link.unread_messages == sum(read)
    assert link.ignored_messages == link.unread_messages + link.refused_messages - replies
    assert link.slot is None and link.command is None       # nothing taken from it
    flood.close()


def test_the_controllers_command_is_taken_while_a_stranger_floods(link):
    """The controller's command gets through within a few services while another connection floods
    non-stop (ZeroMQ queues each peer apart and takes from them in turn)."""
    ctl = dealer(link)
    ctl.send(pack({"type": "hello", "name": "pid"}))
    serve(link, lambda: link.slot is not None)
    assert unpack(ctl.recv())["type"] == "welcome"
    stop = threading.Event()

    def flooding():
        s = dealer(link)
        cmd = pack({"type": "command", "k": 3, "u": [9, 9]})
        while not stop.is_set():
            for _ in range(1000):
                s.send(cmd)
        s.close()

    th = threading.Thread(target=flooding, daemon=True)
    th.start()
    try:
        time.sleep(0.2)
        for k in range(3):
            link.publish({"type": "sample", "k": k})
            assert unpack(ctl.recv())["k"] == k
            ctl.send(pack({"type": "command", "k": k, "u": [0.5, -0.5]}))
            calls = serve(link, lambda: link.command is not None, k)
            assert link.command == [0.5, -0.5] and calls < 50, calls
    finally:
        stop.set()
        th.join(5)
    assert link.ignored_messages > 0


def test_a_lost_controller_must_say_hello_again(link):
    """Once the watchdog gave up on it, a controller's commands are refused (code ``lost``) and the
    slot stays free until it says hello again; GatewayClient does so by itself."""
    client = GatewayClient(link.endpoint, "pid", lane=False, context=link.ctx)
    th = threading.Thread(target=lambda: serve(link, lambda: link.slot is not None), daemon=True)
    th.start()
    client.connect(5)
    th.join(5)
    link.lose(7)
    assert not link.controlled
    link.publish({"type": "sample", "k": 8, "t": 0.008, "x": [0.0], "faults": ["watchdog"], "a": [0.0, 0.0]})
    s = client.next_sample(2)
    client.send_command(s.k, [1.0, 1.0])
    serve(link, lambda: link.refused_messages == 1, 8)
    assert link.command is None and not link.controlled            # refused, not taken
    assert client.next_sample(0.5) is None and client.rehellos == 1   # the refusal: it said hello again
    serve(link, lambda: link.controlled, 8)
    assert any("said hello again" in d for _, _, d in link.events)
    client.close()


def test_a_controller_that_failed_says_so_in_its_bye(link):
    client = GatewayClient(link.endpoint, "broken", lane=False, context=link.ctx)
    th = threading.Thread(target=lambda: serve(link, lambda: link.slot is not None), daemon=True)
    th.start()
    client.connect(5)
    th.join(5)
    with pytest.raises(ValueError, match="'ux'.*outputs: u_x, u_y"):
        client.send_command(0, {"ux": 1.0})                        # a typo is the controller's error, not NaN
    client.close("KeyError: 'x'")
    serve(link, lambda: link.slot is None)
    assert link.failures and "KeyError: 'x'" in link.failures[0][1] and "'broken'" in link.failures[0][1]


def test_a_client_with_no_gateway_says_so_early_and_waits_on(tmp_path):
    """Any start order: a controller started before its gateway waits for it (up to its connect
    time-out), but says after a few seconds that none has answered and how to start one."""
    said = []
    client = GatewayClient(f"ipc://{tmp_path}/nobody", "early", lane=False)
    t0 = time.monotonic()
    with pytest.raises(GatewayError, match="no gateway answered"):
        client.connect(1.0, notice=said.append, notice_after_s=0.3)
    assert said == [0.3] and time.monotonic() - t0 >= 1.0          # told once, and it waited on
    client.close()
