"""The hostile bus and the hostile client through the real processes (issue 15): the flood of the
issue (30 000 frames, 30 % on the schema's ids) onto a realtime gateway holding the CNC's axes,
on the shared-memory carrier and on the CAN stand-in; and random messages to the gateway's
control and status endpoints. The same code as ``hil fuzz bus|protocol``."""
import pytest

from hiltools import fuzz

pytestmark = pytest.mark.hil


def test_a_bus_flood_latches_bus_intrusion_and_no_forged_value_reaches_the_record(private_bus):
    rep = fuzz.run_bus("cnc-virtual", private_bus, frames=30_000, seed=3, duration_s=5.0)
    assert rep["sent"] == 30_000
    assert rep["checks"] == {k: True for k in rep["checks"]}, rep
    assert "bus_intrusion" in rep["faults"]
    # no forged position reached the interlocks (a flood that starves the real answers on a 2-core
    # machine may let an input go stale: that is the safe end, and allowed here)
    assert not {"soft_limit", "speed_limit"} & {f.split(":")[0] for f in rep["faults"]}, rep["faults"]   # kind:source
    rej = rep["bus"]["rejected"]
    assert rej["bus"]["intrusion"] == rep["bus"]["foreign_frames"] > 0
    assert rej["bus"]["unknown_id"] > 0 and rej["nodes"]["implausible"] > 0      # forged heartbeats of node 11 etc.
    assert rej["x"]["implausible"] > 0                           # forged encoder frames: refused, not recorded
    for p in rep["record_checks"]["positions"].values():
        assert p["max_step_mm_per_sample"] <= p["allowed_step_mm"]
    if "transport.interface=\"udp_multicast\"" in private_bus:
        # on the CAN stand-in the device node tells senders apart: forged SYNCs and commands not taken
        assert sum(rep["device"]["second_sender"].values()) > 0


def test_random_client_messages_are_refused_and_the_loop_goes_on(shm_name):
    rep = fuzz.run_protocol("cnc-virtual", [f'transport.name="{shm_name}"'], messages=1500, seed=5, duration_s=5.0)
    assert rep["checks"] == {k: True for k in rep["checks"]}, rep


def test_fuzz_refuses_a_rig_that_is_not_local():
    with pytest.raises(fuzz.NotLocal, match="not a virtual rig on a local transport"):
        fuzz.run_bus("cnc-socketcan", [], frames=10)
