import pytest

from drivers.busload import frame_bits
from gateway.config import list_rigs, load_rig


def test_frame_bits_match_the_classic_can_formula():
    assert frame_bits(8, worst_case=False) == 111
    assert frame_bits(8) == 135          # the "~130 bits" of an 8-byte frame
    assert frame_bits(0) == 55
    assert [frame_bits(n) for n in range(9)] == [55 + 10 * n for n in range(9)]
    with pytest.raises(ValueError):
        frame_bits(9)


@pytest.mark.parametrize("rig", list_rigs())
def test_one_sample_fits_half_a_1Mbit_bus(rig, schema):
    load = load_rig(rig).bus_load(schema)
    assert load["budget_bits"] == 1000
    assert load["bits_worst_sample"] <= 500, load
    assert "SYNC" in load["frames"] and "NODE_STATUS_<node>" in load["frames"]


def test_heartbeat_every_sample_would_overload_the_cnc_bus(schema):
    # the reason heartbeats are staggered: with every node every sample the CNC exceeds half the bus
    rig = load_rig("cnc-virtual", ["rig.heartbeat_every_samples=1"])
    assert rig.bus_load(schema)["bits_worst_sample"] > 500
