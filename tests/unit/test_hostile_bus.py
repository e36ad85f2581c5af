"""A hostile bus, piece by piece: plausibility at the edge, intrusion detection, the nodes' SYNC
policy and their second-sender check (issue 15)."""
import pytest

from drivers.node_status import ERROR_CODES
from drivers.schema import SYNC_ID
from drivers.transport.base import Frame
from gateway.config import load_rig
from gateway.safety import FAULT_BITS, SafetySupervisor
from virtual_hw.config import load_virtual_rig
from virtual_hw.node import NodeHost, SyncPolicy

RES = 1.075e-4      # the CNC encoders' mm per count


def enc(schema, x, y):
    c = schema.message("CNC_ENCODER")
    return Frame(c.frame_id, c.encode((x, y)))


# ------------------------------------------------------------------ plausibility
def test_an_encoder_step_faster_than_the_axis_is_refused_and_the_last_value_holds(cnc, schema):
    d, x, y = cnc.dispatcher, cnc.inputs["x"], cnc.inputs["y"]
    assert d.dispatch(enc(schema, 1000, 2000), 0)
    # 40 mm/s at 1 ms: 0.04 mm = 372 counts a sample (+2); 400 counts is too far for x
    assert not d.dispatch(enc(schema, 1000 + 400, 2000), 1)
    assert (x.counts, x.last_k, y.counts, y.last_k) == (1000, 0, 2000, 0)     # y refused with it: one frame
    assert d.rejections() == {"x": {"implausible": 1}, "y": {"implausible": 1}}
    assert x.rejected["implausible"] == 1
    assert d.dispatch(enc(schema, 1000 + 370, 2000 - 370), 1)                  # a step the axis can make
    assert x.position_mm == pytest.approx(1370 * RES)
    # after a gap the allowed step grows with the samples since the last accepted frame
    assert d.dispatch(enc(schema, 1370 + 3 * 370, 1630), 4)


def test_a_restarted_encoder_is_taken_once_the_time_since_allows_its_step(cnc, schema):
    d, x = cnc.dispatcher, cnc.inputs["x"]
    d.dispatch(enc(schema, 200_000, 0), 0)                  # x at 21.5 mm
    refused = [k for k in range(1, 700) if not d.dispatch(enc(schema, 0, 0), k)]
    # 200 000 counts at 372.1 counts a sample: refused for the first 537 samples, then taken
    assert refused == list(range(1, 538)) and x.counts == 0


def test_a_force_step_faster_than_the_rig_is_refused(fef, schema):
    d, f = fef.dispatcher, fef.inputs["force"]
    lc = schema.message("LOAD_CELL")
    assert d.dispatch(Frame(lc.frame_id, lc.encode((10,))), 0)                 # 70 N
    # 500 kN/s at 1 ms = 500 N (+ 2 counts, 14 N): 80 counts (560 N) is too much
    assert not d.dispatch(Frame(lc.frame_id, lc.encode((90,))), 1)
    assert f.force_N == pytest.approx(70.0) and f.rejected["implausible"] == 1
    assert d.dispatch(Frame(lc.frame_id, lc.encode((80,))), 1)                 # 490 N: possible
    assert f.force_N == pytest.approx(560.0)


def test_a_dynamometer_component_step_faster_than_the_rig_is_refused(cnc, schema):
    d, dyn = cnc.dispatcher, cnc.inputs["forces"]
    c = schema.message("DYNAMOMETER")
    assert d.dispatch(Frame(c.frame_id, c.encode((1.0, 2.0, 3.0))), 0)
    assert not d.dispatch(Frame(c.frame_id, c.encode((1.0, 2.0, 203.6))), 1)  # f_z +200.6 N in 1 ms
    assert dyn.forces_N == pytest.approx((1.0, 2.0, 3.0)) and dyn.rejected["implausible"] == 1
    assert d.dispatch(Frame(c.frame_id, c.encode((-150.0, 2.0, 3.0))), 1)


def test_a_second_answer_to_one_sync_is_refused_once_the_loop_runs(cnc, schema):
    d, x = cnc.dispatcher, cnc.inputs["x"]
    assert d.dispatch(enc(schema, 10, 10), 0) and d.dispatch(enc(schema, 11, 11), 0)    # the join: repeats are fine
    d.answer_once_per_sample()
    assert d.dispatch(enc(schema, 12, 12), 0)                # the loop's sample 0 answers again
    assert not d.dispatch(enc(schema, 13, 13), 0)            # a second frame in sample 0
    assert x.counts == 12 and d.rejections() == {"x": {"implausible": 1}, "y": {"implausible": 1}}
    assert d.dispatch(enc(schema, 14, 14), 1)


# ------------------------------------------------------------------ intrusion
def supervised(schema, rig_name):
    rig = load_rig(rig_name)
    ds = rig.drivers.build(schema)
    outs = tuple(ds.dacs)
    sup = SafetySupervisor(rig.safety, outs, {n: 10.0 for n in outs}, {n: 0.0 for n in outs}, ds.inputs)
    ds.dispatcher.guard(ds.sent_ids())
    sup.watch_bus(ds.dispatcher)
    return sup, ds


def test_a_foreign_command_or_sync_latches_bus_intrusion_in_the_same_sample(schema):
    sup, ds = supervised(schema, "cnc-virtual")
    d = ds.dispatcher
    for k in range(5):
        d.dispatch(enc(schema, k, k), k)
        assert sup.check(k, [1.0, -1.0]) == [1.0, -1.0]
    dac = schema.message("CNC_DAC")
    assert not d.dispatch(Frame(dac.frame_id, dac.encode((5.0, 5.0))), 5)         # someone else's command
    assert sup.check(5, [1.0, -1.0]) == [0.0, 0.0]                                 # safe in that sample
    assert "bus_intrusion" in sup.latched and sup.faults_word & FAULT_BITS["bus_intrusion"]
    assert "CNC_DAC (0x101)" in sup.latched["bus_intrusion"].detail
    d.dispatch(Frame(SYNC_ID, bytes([77])), 6)
    assert d.foreign_ids() == {"SYNC (0x080)": 1, "CNC_DAC (0x101)": 1}
    assert d.rejections()["bus"] == {"intrusion": 2}
    assert sup.check(6, [1.0, -1.0]) == [0.0, 0.0]
    # a reset is refused until the bus has been quiet for quiet_samples (1000), then clears it
    assert "bus_intrusion" in sup.reset(500)["kept"]
    assert sup.reset(1006)["cleared"] == ["bus_intrusion"]


def test_the_pmac_start_id_is_guarded_on_the_fef(schema):
    sup, ds = supervised(schema, "fef-virtual")
    st = schema.message("PMAC_START")
    ds.dispatcher.dispatch(Frame(st.frame_id, bytes([3])), 2)
    sup.check(2, [1.0])
    assert "bus_intrusion" in sup.latched


# ------------------------------------------------------------------ the nodes
@pytest.fixture
def host(schema):
    cfg = load_virtual_rig("cnc-virtual", ["devices.cnc.friction.enabled=false"])
    return NodeHost(cfg.build(schema), schema, heartbeat_every=10, sync=SyncPolicy(max_gap_samples=32))


def sync(k, sender=None):
    return Frame(SYNC_ID, bytes([k & 0xFF]), sender=sender)


def heartbeat_error(schema, out):
    hb = schema.message("NODE_STATUS_CNC_ENC")
    for fid, data in out:
        if fid == hb.frame_id:
            return ERROR_CODES[hb.decode(data)[2]]
    return None


def test_a_sync_jump_beyond_the_rig_is_refused_not_advanced_through(host, schema):
    for k in range(5):
        host.handle(sync(k))
    assert host.k == 4
    assert host.handle(sync(4 + 100)) == [] and host.k == 4          # a forged counter: no step
    assert host.status()["refused_syncs"] == 1
    out = host.handle(sync(5))                                        # the gateway's next SYNC
    assert host.k == 5 and out
    for k in range(6, 12):
        out = host.handle(sync(k))
        if heartbeat_error(schema, out) is not None:
            break
    assert heartbeat_error(schema, out) == "SYNC_REFUSED"
    # a gap the rig allows (a stall of the gateway) is advanced through, as before
    host.handle(sync(host.k + 20))
    assert host.sync_gaps == 1 and host.status()["refused_syncs"] == 1


def test_a_long_real_stall_relocks_when_the_next_sync_follows(host):
    for k in range(3):
        host.handle(sync(k))
    assert host.handle(sync(2 + 60)) == []             # 60 samples of stall: beyond 32, refused ...
    assert host.handle(sync(2 + 61)) != []             # ... its successor next: re-locked
    assert host.k == 63 and host.missed_syncs == 60


def test_sync_and_commands_from_a_second_sender_are_not_taken(host, schema):
    host.handle(sync(0, "gw"))
    host.handle(sync(1, "gw"))
    dac = schema.message("CNC_DAC")
    assert host.handle(Frame(dac.frame_id, dac.encode((9.0, 9.0)), sender="intruder")) == []
    assert host.handle(sync(2, "intruder")) == [] and host.k == 1
    assert host.status()["second_sender"] == {"CNC_DAC": 1, "SYNC": 1}
    host.handle(Frame(dac.frame_id, dac.encode((1.0, 0.0)), sender="gw"))
    assert host.plant.status()["u_V"][0] == pytest.approx(1.0, abs=1e-3)
    out = []
    for k in range(2, 12):
        out = host.handle(sync(k, "gw"))
        if heartbeat_error(schema, out) is not None:
            break
    assert heartbeat_error(schema, out) == "SECOND_SENDER"


@pytest.fixture
def quiet_at_once(monkeypatch):
    """The SYNCs' pause before a rejoin, here between two calls (a restarted gateway takes ~1 s)."""
    import virtual_hw.node as node
    monkeypatch.setattr(node, "REJOIN_QUIET_S", 0.0)


@pytest.mark.parametrize("k_before", [40, 100, 200, 300])
def test_a_restarted_gateways_sync0_is_a_join_from_any_counter(host, k_before, quiet_at_once):
    """A gateway restarted while the node runs starts again at SYNC(0): whatever the node's counter
    (a jump 'ahead' the rig refuses, or 'behind' that would be answered as a repeat and freeze the
    plant), the node counts from 0 again at once, its plant going on where it was, no step."""
    for k in range(k_before + 1):
        host.handle(sync(k))
    t = host.plant.t_s
    assert host.handle(sync(0)) != [] and host.k == 0 and host.plant.t_s == t
    assert host.handle(sync(0)) != [] and host.k == 0 and host.plant.t_s == t      # the join's repeat
    for k in range(1, 5):
        assert host.handle(sync(k)) != []
    assert host.k == 4 and host.plant.t_s == pytest.approx(t + 4e-3)
    assert host.status()["rejoins"] == 1 and host.status()["refused_syncs"] == 0


def test_the_wrap_and_a_stall_through_it_are_not_a_rejoin(host):
    for k in range(256):
        host.handle(sync(k))
    host.handle(sync(256))                               # counter 0 in sequence: the wrap
    assert host.k == 256
    for k in range(257, 500):
        host.handle(sync(k))
    host.handle(sync(512 + 3))                           # a stall of 16 samples through the wrap
    assert host.k == 515 and host.status()["rejoins"] == 0


def test_a_new_sender_is_followed_only_once_the_master_has_gone_quiet(host, monkeypatch, quiet_at_once):
    import virtual_hw.node as node
    for k in range(50):
        host.handle(sync(k, "old-gw"))
    assert host.handle(sync(0, "new-gw")) == [] and host.k == 49     # the master runs: refused
    monkeypatch.setattr(node, "MASTER_SILENT_S", 0.0)                    # ... it has gone quiet
    assert host.handle(sync(0, "new-gw")) != [] and host.k == 0 and host.master == "new-gw"
    assert host.handle(sync(1, "new-gw")) != [] and host.k == 1
    assert host.handle(sync(50, "old-gw")) == []                         # the old one is the stranger now
    assert host.status()["new_masters"] == 1


def test_a_lagging_devices_caught_up_answer_is_refused_but_said_at_info(cnc, schema, caplog):
    """Two answers in one sample shortly after a sample without one: a device that was late (routine
    on a loaded host), refused and counted like any second frame but logged at INFO; a second
    frame with no gap in the 8 samples before it is still a WARNING, logged apart."""
    d = cnc.dispatcher
    d.answer_once_per_sample()
    assert d.dispatch(enc(schema, 1, 1), 0)
    with caplog.at_level("INFO", logger="drivers.dispatch"):
        assert d.dispatch(enc(schema, 3, 3), 2)                # sample 1 had none: the late answer of 1
        assert not d.dispatch(enc(schema, 4, 4), 2)            # ... and 2's own: refused, counted
        for k in range(3, 12):
            assert d.dispatch(enc(schema, 2 + k, 2 + k), k)
        assert not d.dispatch(enc(schema, 99, 99), 11)         # 9 samples without a gap: someone else's
    said = [(r.levelname, r.getMessage()) for r in caplog.records if "second frame" in r.getMessage()]
    assert [lv for lv, _ in said] == ["INFO", "INFO", "WARNING", "WARNING"], said       # (x and y)
    assert "catching up" in said[0][1] and "answers each SYNC once" in said[2][1]
    assert d.rejections() == {"x": {"implausible": 2}, "y": {"implausible": 2}} and cnc.inputs["x"].counts == 13


def test_a_stray_sync0_in_a_running_stream_is_refused_not_a_rejoin(host):
    """On a carrier that does not tell senders apart, one SYNC(0) amid the gateway's SYNCs (no pause
    before it) is a jump like any other: refused, and the stream goes on in sequence."""
    for k in range(150):
        host.handle(sync(k))
    assert host.handle(sync(0)) == [] and host.k == 149               # 150-224 ahead: refused
    assert host.handle(sync(150)) != [] and host.k == 150 and host.status()["rejoins"] == 0
