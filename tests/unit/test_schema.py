import math
import random

import cantools
import pytest

from drivers.errors import EncodeError, FrameError, SchemaError
from drivers.schema import Schema
from tests.conftest import random_values

REQUIRED = {
    "SYNC": {"counter"},
    "CNC_DAC": {"u_x", "u_y"},
    "CNC_ENCODER": {"x_counts", "y_counts"},
    "DYNAMOMETER": {"f_x", "f_y", "f_z"},
    "RAM_DAC": {"u_ram"},
    "RAM_ENCODER": {"ram_counts"},
    "LOAD_CELL": {"raw"},
    "PMAC_FEED": {"feed_raw", "ram_ref_raw", "extrude", "program_state"},
    **{f"NODE_STATUS_{n}": {"node", "state", "error_code", "counter"}
       for n in ("CNC_ENC", "CNC_DYN", "FEF_RAM", "FEF_LC", "PMAC_IO")},
}


def test_each_node_has_its_own_heartbeat_id_0x700_plus_node(schema):
    from drivers.node_status import NODE_NUMBERS, heartbeat_message
    for name, n in NODE_NUMBERS.items():
        m = schema.message(heartbeat_message(name))
        assert m.frame_id == 0x700 + n and m.senders == (name,)


def test_schema_has_every_required_message_and_signal(schema):
    for name, sigs in REQUIRED.items():
        assert set(schema.message(name).signal_names) == sigs, name
    assert schema.message("SYNC").frame_id == 0x080
    assert all(m.length <= 8 for m in schema.messages)
    assert len({m.frame_id for m in schema.messages}) == len(schema.messages)


def test_units_are_stated(schema):
    assert schema.message("CNC_DAC").signal("u_x").unit == "V"
    assert schema.message("RAM_DAC").signal("u_ram").unit == "V"
    assert {s.unit for s in schema.message("DYNAMOMETER").signals} == {"N"}


def test_fast_codec_is_bit_identical_to_cantools(schema):
    rng = random.Random(1)
    for codec in schema.messages:
        assert codec.fast, codec
        ref = schema.db.get_message_by_name(codec.name)
        for _ in range(300):
            values = random_values(codec, rng)
            data = codec.encode(values)
            assert data == bytes(ref.encode(dict(zip(codec.signal_names, values)), strict=True)), codec.name
            ours = codec.decode(data)
            theirs = ref.decode(data, decode_choices=False)
            for name, v in zip(codec.signal_names, ours):
                assert v == pytest.approx(theirs[name], abs=1e-12), (codec.name, name)
            assert codec.decode_raw(data) == tuple(
                round((v - s.offset) / s.scale) for v, s in zip(values, codec.signals))


def test_encode_rounds_to_the_nearest_code(schema):
    dac = schema.message("CNC_DAC")
    lsb = dac.signal("u_x").scale
    data = dac.encode({"u_x": 1.0 + 0.4 * lsb, "u_y": -1.0 - 0.6 * lsb})
    ux, uy = dac.decode(data)
    assert ux == pytest.approx(round(1.0 / lsb) * lsb)
    assert uy == pytest.approx(round((-1.0 - 0.6 * lsb) / lsb) * lsb)


@pytest.mark.parametrize("bad", [10.5, -10.01, math.nan, math.inf, "3"])
def test_encode_refuses_values_outside_the_signal_range(schema, bad):
    with pytest.raises(EncodeError, match="u_x"):
        schema.message("CNC_DAC").encode({"u_x": bad, "u_y": 0.0})


def test_encode_names_a_missing_signal(schema):
    with pytest.raises(EncodeError, match="u_y"):
        schema.message("CNC_DAC").encode({"u_x": 0.0})


def test_decode_checks_length_and_range(schema):
    enc = schema.message("CNC_ENCODER")
    with pytest.raises(FrameError) as e:
        enc.decode(b"\x00" * 7)
    assert e.value.reason == "bad_length"
    lc = schema.message("LOAD_CELL")
    with pytest.raises(FrameError) as e:
        lc.decode((3000).to_bytes(2, "little", signed=True))
    assert e.value.reason == "out_of_range" and "LOAD_CELL.raw" in e.value.detail and "2047" in e.value.detail
    with pytest.raises(FrameError) as e:
        schema.decode(0x3FF, b"")
    assert e.value.reason == "unknown_id"


def test_unknown_message_or_signal_is_a_schema_error(schema):
    with pytest.raises(SchemaError, match="CNC_DAC"):
        schema.message("CNC_DAQ")
    with pytest.raises(SchemaError, match="u_x, u_y"):
        schema.message("CNC_DAC").index("u_z")


MUX_DBC = '''VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 291 MUXED: 4 A
 SG_ sel M : 0|8@1+ (1,0) [0|255] "" B
 SG_ a m1 : 8|16@1+ (1,0) [0|65535] "" B
 SG_ b m2 : 8|16@1+ (0.5,0) [0|1000] "mm" B
BO_ 292 MOTOROLA: 2 A
 SG_ big : 7|16@0- (0.1,0) [-100|100] "N" B
'''


def test_messages_the_fast_path_cannot_express_fall_back_to_cantools(tmp_path):
    p = tmp_path / "other.dbc"
    p.write_text(MUX_DBC)
    s = Schema(p)
    mux, moto = s.message("MUXED"), s.message("MOTOROLA")
    assert not mux.fast and not moto.fast
    assert moto.decode(moto.encode({"big": -12.3}))[0] == pytest.approx(-12.3)
    with pytest.raises(FrameError) as e:
        moto.decode(moto._message.encode({"big": 500}, strict=False))
    assert e.value.reason == "out_of_range"
    # a multiplexer value the DBC does not define: the payload does not decode
    with pytest.raises(FrameError) as e:
        mux.decode(bytes([9, 0, 0, 0]))
    assert e.value.reason == "undecodable"


def test_missing_dbc_is_a_clear_error(tmp_path):
    with pytest.raises(SchemaError, match="does not exist"):
        Schema(tmp_path / "nope.dbc")


def test_shipped_dbc_loads_with_plain_cantools(schema):
    db = cantools.database.load_file(str(schema.path))
    assert db.get_message_by_frame_id(0x80).name == "SYNC"
