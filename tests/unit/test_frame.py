"""The sample as a frame (gateway/frame.py): two frames alternate, each finished frame reaches every
sink once, the observers' sink counts (un)subscriptions and sends only while one is subscribed."""
import math

import zmq

from gateway.frame import FramePair, ObserverSink, RecordSink
from hillink.protocol import unpack


def test_two_frames_alternate_and_a_finished_one_is_taken_once():
    fp = FramePair()
    a = fp.current
    a.k = 7
    fp.finish()
    b = fp.current
    assert b is not a and fp.finished is a
    assert fp.take() is a and fp.take() is None          # once
    b.k = 8
    fp.finish()
    assert fp.current is a and fp.take() is b            # no third frame: nothing allocated per sample


class FakeRecorder:
    def __init__(self):
        self.rows, self.names = [], None

    def append(self, *row):
        self.rows.append(row)

    def trace_names(self, names):
        self.names = names


class FakeLink:
    new_trace_names = ["e_c_um"]


def test_the_record_sink_writes_nan_for_no_command_and_takes_the_trace_names_once():
    rec, link = FakeRecorder(), FakeLink()
    sink = RecordSink(rec, link, 2, started_s=1.0)
    fp = FramePair()
    f = fp.current
    f.k, f.t_s, f.values, f.requested, f.controlled, f.applied = 3, 0.003, [1.0, 2.0], None, True, [0.0, 0.0]
    f.wall_ns, f.late_ns, f.turnaround_ns = 3_000_000_000, 1500, -1
    sink.on_sample(f)
    k, t, values, requested, applied, _w, _c, missed, wall, late_us, turn_us, *_ = rec.rows[0]
    assert (k, values, missed, wall, late_us) == (3, [1.0, 2.0], True, 2.0, 1.5)
    assert all(math.isnan(v) for v in requested) and len(requested) == 2 and math.isnan(turn_us)
    assert rec.names == ["e_c_um"] and link.new_trace_names is None


def test_the_observer_sink_sends_only_while_someone_is_subscribed(tmp_path):
    ctx = zmq.Context.instance()
    pub = ctx.socket(zmq.XPUB)
    pub.setsockopt(zmq.LINGER, 0)
    ep = f"ipc://{tmp_path}/obs"
    pub.bind(ep)
    sink = ObserverSink(pub)
    fp = FramePair()
    f = fp.current
    f.k, f.t_s, f.values, f.applied, f.requested, f.faults, f.side = 1, 0.001, [0.5], [1.0], [1.0], [], True
    sink.on_sample(f)
    assert sink.observers == 0
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(ep)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    for _ in range(200):                     # the subscription reaches the XPUB asynchronously
        sink.on_sample(f)
        if sink.observers:
            break
        sub.poll(10)
    assert sink.observers == 1
    assert sub.poll(1000) and unpack(sub.recv())["x"] == [0.5]
    f.side = False                           # between looks at the side sockets: still sent, subs not read
    sink.on_sample(f)
    assert sub.poll(1000) and unpack(sub.recv())["k"] == 1
    sub.close()
    pub.close()
