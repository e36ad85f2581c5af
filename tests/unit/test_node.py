"""The node host: SYNC -> step -> answer; zero-order hold; heartbeats; bad commands; SYNC gaps."""
import pytest

from drivers.node_status import ERROR_CODES
from drivers.transport.base import Frame
from virtual_hw.config import load_virtual_rig
from virtual_hw.node import NodeHost


@pytest.fixture
def host(schema):
    cfg = load_virtual_rig("cnc-virtual", ["devices.cnc.friction.enabled=false"])
    return NodeHost(cfg.build(schema), schema, heartbeat_every=10)


def sync(schema, k):
    return Frame(0x080, schema.message("SYNC").encode_raw((k & 0xFF,)))


def dac(schema, ux, uy):
    c = schema.message("CNC_DAC")
    return Frame(c.frame_id, c.encode((ux, uy)))


def ids(frames):
    return [fid for fid, _ in frames]


def test_first_sync_answers_without_stepping(host, schema):
    out = host.handle(sync(schema, 0))
    assert host.plant.t_s == 0.0 and ids(out) == [0x181]


def test_each_sync_advances_one_period_with_the_held_command(host, schema):
    host.handle(sync(schema, 0))
    host.handle(dac(schema, 2.0, -1.0))
    for k in range(1, 6):
        host.handle(sync(schema, k))
    assert host.plant.t_s == pytest.approx(5e-3)
    assert host.plant.u == pytest.approx([2.0, -1.0], abs=1e-3)   # held over all five periods
    assert host.plant.x.v_mm_s > 0 and host.plant.y.v_mm_s < 0


def test_heartbeats_are_staggered_by_node_number(host, schema):
    beats = []
    for k in range(30):
        out = host.handle(sync(schema, k))
        if 0x701 in ids(out):
            beats.append(k)
    assert beats == [1, 11, 21]            # node 1 in slot 1 of every 10


def test_bad_command_keeps_the_previous_one_and_is_reported(host, schema):
    host.handle(sync(schema, 0))
    host.handle(dac(schema, 1.0, 1.0))
    host.handle(Frame(0x101, b"\x00\x80\x00\x80"))                  # -32768 codes: below -10 V
    host.handle(Frame(0x101, b"\x00"))                              # wrong length
    assert host.plant.u == pytest.approx([1.0, 1.0], abs=1e-3)
    assert host.dispatcher.rejections() == {"cmd:CNC_DAC": {"out_of_range": 1, "bad_length": 1}}
    out = dict(host.handle(sync(schema, 1)))                        # node 1 heartbeat slot
    node, state, err, counter = schema.message("NODE_STATUS_CNC_ENC").decode(out[0x701])
    assert (node, ERROR_CODES[err], counter) == (1, "BAD_COMMAND", 1)


def test_lost_syncs_advance_time_and_are_reported(host, schema):
    host.handle(sync(schema, 0))
    host.handle(dac(schema, 1.0, 0.0))
    host.handle(sync(schema, 1))
    out = dict(host.handle(sync(schema, 11)))                       # 9 SYNCs never arrived
    assert host.k == 11 and host.plant.t_s == pytest.approx(11e-3)
    assert host.missed_syncs == 9
    node, state, err, counter = schema.message("NODE_STATUS_CNC_ENC").decode(out[0x701])
    assert ERROR_CODES[err] == "SYNC_GAP" and counter == 11


def test_a_repeated_sync_is_answered_without_stepping(host, schema):
    host.handle(sync(schema, 0))
    host.handle(sync(schema, 1))
    t = host.plant.t_s
    out = host.handle(sync(schema, 1))
    assert host.plant.t_s == t and ids(out) == [0x181]


def test_other_nodes_frames_are_ignored(host, schema):
    lc = schema.message("LOAD_CELL")
    assert host.handle(Frame(lc.frame_id, lc.encode((3,)))) == []
    assert host.dispatcher.total_rejected == 0


def test_lost_answers_are_not_sent_but_time_goes_on(schema):
    cfg = load_virtual_rig("cnc-virtual", ["devices.faults.lost_answers=[2, 3]"])
    host = NodeHost(cfg.build(schema), schema, heartbeat_every=10, faults=cfg.faults)
    answers = [host.handle(sync(schema, k)) for k in range(6)]
    assert [bool(a) for a in answers] == [True, True, False, False, True, True]
    assert host.plant.t_s == pytest.approx(5e-3) and host.status()["lost_answers"] == 2


@pytest.mark.parametrize("value,words", [("[0]", ">= 1"), ("3", "a list"), ("[1.5]", "expected an integer"), ("[true]", "expected an integer")])
def test_bad_lost_answers_are_refused(value, words):
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match="devices.faults.lost_answers") as e:
        load_virtual_rig("cnc-virtual", [f"devices.faults.lost_answers={value}"])
    assert words in str(e.value)


def test_a_node_with_idle_exit_that_never_hears_a_sync_gives_up(host):
    """A gateway that died before its join must not leave an orchestrated node running for ever."""
    import time

    class Silent:
        def recv(self, timeout_s):
            time.sleep(min(timeout_s, 0.01))
            return None

    t0 = time.monotonic()
    st = host.serve(Silent(), idle_exit_s=0.1, first_sync_s=0.3)
    assert 0.3 <= time.monotonic() - t0 < 5.0 and st["syncs"] == 0
    assert host.counts["no_first_sync"] == 1
