"""Each bad-input case: counted per driver and per reason, logged once, dropped, last value kept."""
import logging

import can
import pytest

from drivers.dispatch import FrameDispatcher
from drivers.transport import CanTransport, ZmqTransport
from drivers.transport.base import Frame
from gateway.config import load_rig


def good_encoder(schema, x, y):
    c = schema.message("CNC_ENCODER")
    return Frame(c.frame_id, c.encode((x, y)))


def test_unknown_id_is_counted_on_the_bus_and_logged_once(cnc, schema, caplog):
    d = cnc.dispatcher
    d.dispatch(good_encoder(schema, 100, 200), 0)
    with caplog.at_level(logging.WARNING, logger="drivers.dispatch"):
        for _ in range(5):
            assert d.dispatch(Frame(0x3FF, b"\x01\x02"), 1) is False
    assert d.rejections() == {"bus": {"unknown_id": 5}}
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "0x3FF" in msgs[0] and "unknown_id" in msgs[0]
    assert cnc.inputs["x"].counts == 100 and cnc.inputs["x"].last_k == 0


def test_wrong_length_counts_on_every_driver_of_that_message(cnc, schema, caplog):
    d = cnc.dispatcher
    d.dispatch(good_encoder(schema, 100, 200), 0)
    with caplog.at_level(logging.WARNING, logger="drivers.dispatch"):
        d.dispatch(Frame(0x181, b"\x00" * 7), 1)
        d.dispatch(Frame(0x181, b"\x00" * 9), 2)
    x, y = cnc.inputs["x"], cnc.inputs["y"]
    assert x.rejected["bad_length"] == 2 and y.rejected["bad_length"] == 2
    assert d.rejections() == {"x": {"bad_length": 2}, "y": {"bad_length": 2}}
    assert (x.counts, y.counts, x.last_k) == (100, 200, 0)
    assert any("7 bytes, the schema says 8" in r.getMessage() for r in caplog.records)
    assert len(caplog.records) == 2                           # once for x, once for y


def test_out_of_range_value_is_dropped_whole(fef, schema, caplog):
    d = fef.dispatcher
    lc = schema.message("LOAD_CELL")
    d.dispatch(Frame(lc.frame_id, lc.encode((30,))), 0)
    with caplog.at_level(logging.WARNING, logger="drivers.dispatch"):
        d.dispatch(Frame(lc.frame_id, (2500).to_bytes(2, "little", signed=True)), 1)
        d.dispatch(Frame(lc.frame_id, (-3000).to_bytes(2, "little", signed=True)), 2)
    force = fef.inputs["force"]
    assert force.rejected["out_of_range"] == 2
    assert force.force_N == pytest.approx(210.0) and force.last_k == 0
    (rec,) = caplog.records
    assert "LOAD_CELL.raw = 2500" in rec.getMessage() and "[-2048, 2047]" in rec.getMessage()
    pm = schema.message("PMAC_FEED")
    bad_state = (7 << 25).to_bytes(4, "little")              # program_state 7: not a PMAC state
    d.dispatch(Frame(pm.frame_id, bad_state), 3)
    assert fef.inputs["pmac"].rejected["out_of_range"] == 1 and fef.inputs["pmac"].last_k is None


def test_payload_that_does_not_decode(cnc, schema):
    d = cnc.dispatcher
    d.dispatch(good_encoder(schema, 5, 6), 0)
    # carrier-level: an error frame and a remote frame from python-can
    d.dispatch(Frame(0x181, b"", 0.0, False, "CAN error frame"), 1)
    assert d.rejections() == {"bus": {"undecodable": 1}}
    # a driver that cannot take the decoded value keeps its last good one

    class Broken:
        name, message = "broken", "CNC_ENCODER"
        rejected = {}

        def on_frame(self, values, k):
            raise ValueError("sensor says no")

        def reject(self, reason):
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    b = Broken()
    d2 = FrameDispatcher(schema, [cnc.inputs["x"], b])
    d2.dispatch(good_encoder(schema, 9, 9), 2)
    assert b.rejected == {"undecodable": 1} and cnc.inputs["x"].counts == 9


def test_remote_and_error_frames_from_python_can_are_flagged(schema):
    a, b = CanTransport("virtual", "hil-bad-rtr"), CanTransport("virtual", "hil-bad-rtr")
    with a, b:
        a._bus.send(can.Message(arbitration_id=0x181, is_remote_frame=True, dlc=8, is_extended_id=False))
        a._bus.send(can.Message(arbitration_id=0x181, is_error_frame=True, is_extended_id=False))
        a._bus.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=True))
        f1, f3 = b.recv(1), b.recv(1)                 # the error frame is the controller's state, not a frame
        assert b.recv(0.05) is None and b.bus_state.error_frames == 1
    assert "remote" in f1.error
    assert f3.error is None and f3.is_extended_id
    ds_rig = load_rig("cnc-virtual").drivers.build(schema)
    for f in (f1, f3):
        assert ds_rig.dispatcher.dispatch(f, 0) is False
    assert ds_rig.dispatcher.rejections() == {"bus": {"undecodable": 1, "unknown_id": 1}}
    assert ds_rig.inputs["x"].counts is None


def test_malformed_zeromq_messages_are_flagged_not_raised(schema, zmq_endpoints):
    down, up = zmq_endpoints
    with ZmqTransport(down, up, "master") as gw, ZmqTransport(down, up, "node") as node:
        from tests.unit.test_transport import wait_both
        assert wait_both(gw, node)
        node.send_raw_parts([b"\x00\x00\x01\x81"])                       # one part
        node.send_raw_parts([b"\x01\x81", bytes(8)])                     # 2-byte id
        node.send_raw_parts([b"\x00\x00\x01\x81", bytes(12)])            # 12-byte payload
        got = [gw.recv(1.0) for _ in range(3)]
    assert all(f is not None and f.error for f in got)
    ds_rig = load_rig("cnc-virtual").drivers.build(schema)
    for f in got:
        ds_rig.dispatcher.dispatch(f, 0)
    assert ds_rig.dispatcher.rejections() == {"bus": {"undecodable": 3}}


def test_known_frames_for_another_rig_are_ignored_not_rejected(cnc, schema):
    lc = schema.message("LOAD_CELL")
    assert cnc.dispatcher.dispatch(type(good_encoder(schema, 0, 0))(lc.frame_id, lc.encode((1,))), 0) is False
    assert cnc.dispatcher.ignored == {"LOAD_CELL": 1} and cnc.dispatcher.total_rejected == 0


def test_a_heartbeat_for_an_earlier_sync_shows_the_node_out_of_step(cnc, schema):
    ns = schema.message("NODE_STATUS_CNC_ENC")
    cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((1, 2, 0, 20))), 20)     # in step
    assert cnc.nodes.out_of_step == 0
    cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((1, 2, 0, 30))), 31)     # answered SYNC(30) during 31
    assert cnc.nodes.out_of_step == 1 and cnc.nodes.status(31)["1"]["lag_samples"] == 1
    cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((1, 2, 0, 255))), 256)   # the counter wraps
    assert cnc.nodes.nodes[1].lag == 1


def test_node_status_heartbeats_are_tracked(cnc, schema):
    ns = schema.message("NODE_STATUS_CNC_ENC")
    cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((1, 2, 0, 11))), 11)
    st = cnc.nodes.status(12)["1"]
    assert st["state"] == "OPERATIONAL" and st["error"] == "NONE" and not st["silent"]
    assert cnc.nodes.is_silent(1, 11 + 30) and cnc.nodes.is_silent(2, 12)


def test_a_heartbeat_is_matched_to_the_sync_it_answered(cnc, schema):
    ns = schema.message("NODE_STATUS_CNC_ENC")
    cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((1, 2, 0, 40))), 42)     # answered SYNC(40), taken in 42
    assert cnc.nodes.nodes[1].last_k == 40 and cnc.nodes.nodes[1].lag == 2


def test_a_heartbeat_whose_node_is_not_its_id_is_rejected(cnc, schema):
    ns = schema.message("NODE_STATUS_CNC_ENC")
    cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((2, 2, 0, 5))), 5)       # node 2 on node 1's id
    assert cnc.nodes.nodes[1].heartbeats == 0
    assert cnc.dispatcher.rejections() == {"node:CNC_ENC": {"out_of_range": 1}}


def test_a_heartbeat_of_an_undeclared_node_is_refused_as_implausible(cnc, schema):
    ns = schema.message("NODE_STATUS_FEF_LC")                                    # not a CNC node
    assert not cnc.dispatcher.dispatch(Frame(ns.frame_id, ns.encode((4, 2, 0, 4))), 4)
    assert 4 not in cnc.nodes.nodes and cnc.dispatcher.ignored == {}
    assert cnc.dispatcher.rejections() == {"nodes": {"implausible": 1}}


def test_an_expected_node_is_due_from_its_first_slot(cnc):
    nodes = cnc.nodes
    assert nodes.due(1) == []                  # nothing expected before the join
    nodes.expect(1, 0)                         # CNC_ENC answered SYNC(0)
    assert [s.node for s in nodes.due(1)] == [1] and nodes.due(2) == []
    assert [s.node for s in nodes.due(21)] == [1]
    assert nodes.due(31) == []                 # never heard in 30 samples: silent, no longer waited for


def test_rig_nodes_are_checked_against_the_drivers(schema):
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match="CNC_DYN, which is not in rig.nodes"):
        load_rig("cnc-virtual", ['rig.nodes=["CNC_ENC"]'])
    with pytest.raises(ConfigError, match="rig.nodes: 'CNC_X' is not a node"):
        load_rig("cnc-virtual", ['rig.nodes=["CNC_ENC", "CNC_X"]'])
