import math

import pytest

from drivers.dac import Dac, DacBank, DacConfig
from drivers.dynamometer import Dynamometer, DynamometerConfig
from drivers.encoder import CNC_RESOLUTION_MM, Encoder, EncoderConfig
from drivers.load_cell import LoadCell, LoadCellConfig
from drivers.pmac import PmacFeed, PmacFeedConfig


def enc(schema, **kw):
    cfg = EncoderConfig("CNC_ENCODER", "x_counts", CNC_RESOLUTION_MM, **kw)
    return Encoder("x", cfg, schema.message("CNC_ENCODER"))


# ------------------------------------------------------------------ Encoder
def test_encoder_scales_counts_to_mm(schema):
    e = enc(schema)
    e.update_counts(0, 0)
    e.last_k = 0
    e.update_counts(10_000, 1)
    assert e.position_mm == pytest.approx(1.075)            # 10 000 x 0.1075 um
    assert e.velocity_mm_s == pytest.approx(1075.0)          # over one 1 ms sample


def test_encoder_velocity_by_differencing_over_missed_frames(schema):
    e = enc(schema)
    for k, c in ((0, 0), (1, 74), (4, 74 + 3 * 74)):        # frames 2 and 3 missing
        e.on_frame((c, 0), k)
    assert e.velocity_mm_s == pytest.approx(74 * CNC_RESOLUTION_MM / 1e-3)


def test_a_lagging_nodes_catch_up_does_not_read_as_twice_the_speed(schema):
    """In realtime a node that fell behind answers two SYNCs in one sample; the dispatcher refuses
    the second frame (a device answers each SYNC once), so the next accepted step covers two
    periods. Read over the one sample between them it was twice the speed (a spurious
    speed_limit); it is read over the answers."""
    from drivers.dispatch import FrameDispatcher
    from drivers.transport.base import Frame
    e = Encoder("x", EncoderConfig("CNC_ENCODER", "x_counts", resolution_mm=CNC_RESOLUTION_MM, max_speed_mm_s=40.0,
                                   sample_period_s=1e-3), schema.message("CNC_ENCODER"))
    d = FrameDispatcher(schema, [e])
    d.answer_once_per_sample(True)
    codec = schema.message("CNC_ENCODER")
    step = 200                                          # counts per period: 21.5 mm/s, under the 25.4 limit
    v = step * CNC_RESOLUTION_MM / 1e-3

    def frame(c):
        return Frame(codec.frame_id, codec.encode_raw((c, 0)))
    assert d.dispatch(frame(0), 0) and d.dispatch(frame(step), 1)
    assert d.dispatch(frame(2 * step), 2)
    assert not d.dispatch(frame(3 * step), 2)          # the caught-up answer, refused
    assert d.dispatch(frame(4 * step), 3)               # covers two periods
    assert e.velocity_mm_s == pytest.approx(v) and e.caught_up == 1
    assert d.dispatch(frame(5 * step), 4) and e.velocity_mm_s == pytest.approx(v)
    # and the step is plausible: at 30 mm/s (279 counts a period) two periods are more than one
    # sample allows at max_speed_mm_s = 40, not more than two
    assert not d.dispatch(frame(5 * step + 279), 4)     # a second caught-up answer
    assert e.plausible((5 * step + 2 * 279, 0), 5) is None
    assert d.dispatch(frame(5 * step + 2 * 279), 5) and e.velocity_mm_s == pytest.approx(279 * CNC_RESOLUTION_MM / 1e-3)


def test_a_second_frame_in_one_sample_to_drivers_without_a_period_count_is_only_refused(schema):
    """Heartbeat inputs have no ``answered_again``: the dispatcher must not ask them (an exception
    there stopped the gateway's loop under a bus flood)."""
    from drivers.dispatch import FrameDispatcher
    from drivers.node_status import NodeMonitor
    from drivers.transport.base import Frame
    mon = NodeMonitor(schema, ("CNC_ENC",), 10)
    d = FrameDispatcher(schema, list(mon.inputs))
    d.answer_once_per_sample(True)
    codec = schema.message("NODE_STATUS_CNC_ENC")
    hb = Frame(codec.frame_id, codec.encode_raw((1, 2, 0, 5)))
    assert d.dispatch(hb, 5) and not d.dispatch(hb, 5)
    assert d.rejections() == {"node:CNC_ENC": {"implausible": 1}} and mon.nodes[1].heartbeats == 1


@pytest.mark.parametrize("step", [+1000, -1000])
def test_encoder_unwraps_the_32_bit_counter(schema, step):
    e = enc(schema)
    start = 2**31 - 500 if step > 0 else -(2**31) + 500
    c = start
    for k in range(5):
        e.on_frame((c, 0), k)
        c = ((c + step + 2**31) % 2**32) - 2**31            # the hardware counter wraps
    assert e.wraps == 1
    assert e.position_mm == pytest.approx((start + 4 * step) * CNC_RESOLUTION_MM)
    assert e.velocity_mm_s == pytest.approx(step * CNC_RESOLUTION_MM / 1e-3)


def test_encoder_invert_and_home(schema):
    e = enc(schema, invert=True)
    e.on_frame((1000, 0), 0)
    assert e.position_mm == pytest.approx(-1000 * CNC_RESOLUTION_MM)
    e.home(5.0)
    assert e.position_mm == pytest.approx(5.0, abs=CNC_RESOLUTION_MM)
    e.on_frame((1100, 0), 1)
    assert e.position_mm == pytest.approx(5.0 - 100 * CNC_RESOLUTION_MM, abs=CNC_RESOLUTION_MM)
    assert e.velocity_mm_s == pytest.approx(-100 * CNC_RESOLUTION_MM / 1e-3)


def test_encoder_age_and_staleness(schema):
    e = enc(schema, stale_after_samples=3)
    assert e.is_stale(0) and e.age(0) is None               # never heard
    e.on_frame((5, 0), 10)
    assert e.age(10) == 0 and not e.is_stale(10)
    assert not e.is_stale(12)
    assert e.is_stale(13) and e.age(13) == 3                # silent for 3 samples
    assert e.counts == 5                                    # the last value is kept


# ------------------------------------------------------------------ DAC
def dac(schema, signal="u_x", **kw):
    return Dac(signal, DacConfig("CNC_DAC", signal, **kw), schema.message("CNC_DAC"))


def test_dac_quantises_to_the_nearest_code(schema):
    d = dac(schema)
    lsb = 10 / 32767
    assert d.volts_per_code == pytest.approx(lsb)
    out = d.convert(1.23456)
    assert out.code == round(1.23456 / lsb)
    assert abs(out.volts - 1.23456) <= lsb / 2 and not out.clipped


@pytest.mark.parametrize("v,code", [(12.0, 32767), (-12.0, -32767), (10.0, 32767), (-1e9, -32767)])
def test_dac_saturates_at_10_V_and_says_so(schema, v, code):
    d = dac(schema)
    out = d.convert(v)
    assert out.code == code
    assert abs(out.volts) <= 10.0
    assert out.clipped == (abs(v) > 10.0)


def test_dac_limit_tighter_than_the_wire(schema):
    d = dac(schema, limit_V=5.0)
    out = d.convert(7.0)
    assert out.clipped and out.volts <= 5.0 and out.volts == pytest.approx(5.0, abs=1e-3)
    assert d.convert(-7.0).volts >= -5.0


@pytest.mark.parametrize("v", [math.nan, math.inf, -math.inf, None])
def test_dac_non_finite_request_gives_the_safe_value(schema, v):
    d = dac(schema, safe_V=0.0)
    d.convert(3.0)
    out = d.convert(v)
    assert out.invalid and out.code == 0 and out.volts == 0.0
    assert d.invalid == 1


def test_dac_bank_frame_carries_the_applied_volts(schema):
    codec = schema.message("CNC_DAC")
    bank = DacBank(codec, [dac(schema, "u_y"), dac(schema, "u_x")])   # any order
    data = bank.encode([2.5, 11.0])                                   # schema order: u_x, u_y
    ux, uy = codec.decode(data)
    assert ux == pytest.approx(bank.applied_V[0]) and uy == pytest.approx(10.0, abs=1e-3)
    assert bank.dacs[1].clipped and not bank.dacs[0].clipped


def test_dac_bank_needs_every_channel(schema):
    from drivers.errors import SchemaError
    with pytest.raises(SchemaError, match="u_y"):
        DacBank(schema.message("CNC_DAC"), [dac(schema, "u_x")])


# ------------------------------------------------------------------ load cell
def cell(schema, **kw):
    return LoadCell("force", LoadCellConfig(**kw), schema.message("LOAD_CELL"))


def test_a_unipolar_dac_channel_and_the_periodic_spindle_frame(schema):
    """CNC_SPINDLE.u_spindle is a 0-10 V input (10 bits): a negative request clips to 0 V; the
    frame goes every 10th sample (a multiple of the heartbeat period), and its scale in rpm and
    mm per V reaches the controller from the driver table."""
    codec = schema.message("CNC_SPINDLE")
    sp = Dac("u_spindle", DacConfig("CNC_SPINDLE", "u_spindle", per_V=1023.0, per_V_unit="rpm", every_samples=10), codec)
    assert (sp.min_V, sp.limit_V) == (0.0, 10.0)
    assert sp.convert(-3.0).clipped and sp.code == 0 and sp.volts == 0.0
    assert sp.set(7000.0 / 1023.0) == 700                        # one code is 10 rpm at 1023 rpm/V
    with pytest.raises(Exception, match="safe_V = -1.0 V is outside"):
        Dac("u_spindle", DacConfig("CNC_SPINDLE", "u_spindle", safe_V=-1.0), codec)
    z = Dac("u_z", DacConfig("CNC_SPINDLE", "u_z", per_V=0.8191, per_V_unit="mm", every_samples=20), codec)
    with pytest.raises(Exception, match="every_samples differ"):
        DacBank(codec, [sp, z])
    from hilconf import SettingsError
    with pytest.raises(SettingsError, match="per_V and per_V_unit go together"):
        DacConfig("CNC_SPINDLE", "u_z", per_V=1.0)
    from drivers.errors import ConfigError
    from gateway.config import load_rig
    with pytest.raises(ConfigError, match="every_samples.*not a multiple of rig.heartbeat_every_samples"):
        load_rig("cnc-milling-virtual", ["drivers.u_z.every_samples=5", "drivers.u_spindle.every_samples=5"])
    rig = load_rig("cnc-milling-virtual")
    assert rig.drivers.periodic_messages() == [("CNC_SPINDLE", 10)] and rig.bus_load(schema)["bits_worst_sample"] == 495


def test_load_cell_gain_offset_and_7N_resolution(schema):
    c = cell(schema, gain_N_per_count=7.0, offset_counts=3)
    c.on_frame((30,), 0)
    assert c.force_N == pytest.approx(7.0 * 27)
    assert c.resolution_N == 7.0
    steps = set()
    for raw in range(0, 50):
        c.update_raw(raw)
        steps.add(round(c.force_N / 7.0, 9))
    assert all(float(s).is_integer() for s in steps)          # readings move in 7 N steps


def test_load_cell_tare(schema):
    c = cell(schema)
    c.update_raw(10)
    assert c.tare() == pytest.approx(70.0)
    assert c.force_N == 0.0
    c.update_raw(40)
    assert c.force_N == pytest.approx(210.0) and c.gross_N == pytest.approx(280.0)


def test_load_cell_overload_at_the_rated_4448_N(schema):
    c = cell(schema)
    c.update_raw(635)                                          # 4445 N
    assert not c.overload
    c.update_raw(636)                                          # 4452 N > 4448 N
    assert c.overload and c.overloads == 1
    c.update_raw(100)
    assert not c.overload
    c.update_raw(2047)                                         # ADC at full scale: load unknown
    assert c.overload and c.overloads == 2


def test_load_cell_staleness(schema):
    c = cell(schema, stale_after_samples=2)
    c.on_frame((1,), 5)
    assert not c.is_stale(6) and c.is_stale(7)


# ------------------------------------------------------------------ PMAC
def test_pmac_feed_scaling_and_bits(schema):
    p = PmacFeed("pmac", PmacFeedConfig(feed_mm_s_per_count=25.4 / 4095, ram_ref_mm_s_per_count=0.5 / 2047),
                 schema.message("PMAC_FEED"))
    p.on_frame((2725, 41, 1, 1), 3)
    assert p.feed_mm_s == pytest.approx(2725 * 25.4 / 4095)    # 16.9 mm/s, the paper's dash feed
    assert p.ram_ref_mm_s == pytest.approx(0.01, rel=0.01)      # 0.01 mm/s extrusion
    assert p.extrude is True and p.program_state_name == "RUNNING"
    assert not p.feed_saturated
    p.on_frame((4095, -2048, 0, 3), 4)
    assert p.feed_saturated and p.ram_ref_saturated and p.extrude is False and p.program_state_name == "DONE"
    assert p.ram_ref_mm_s < 0
    assert p.is_stale(7) and not p.is_stale(6)


def test_dynamometer_offsets(schema):
    d = Dynamometer("forces", DynamometerConfig(offsets_N=(1.0, 0.0, -0.5)), schema.message("DYNAMOMETER"))
    d.on_frame((10.0, -3.0, 2.0), 0)
    assert d.forces_N == pytest.approx((9.0, -3.0, 2.5))
