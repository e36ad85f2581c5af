"""The virtual rigs as their own processes, driven over the bus exactly as the gateway will."""
import json

import numpy as np
import pytest

from gateway.config import load_rig
from tests.hil.helpers import LockstepMaster, start_virtual
from virtual_hw.config import load_virtual_rig

pytestmark = pytest.mark.hil


def test_another_process_drives_the_virtual_cnc_over_the_bus(schema, private_bus):
    rig = load_rig("cnc-virtual", private_bus)
    ds = rig.drivers.build(schema)
    node = start_virtual("cnc", "cnc-virtual", private_bus)
    master = LockstepMaster(rig, ds, ["x", "y"])
    rng = np.random.default_rng(5)
    volts = [(float(a), float(b)) for a, b in rng.uniform(-5, 5, size=(50, 2)).repeat(20, axis=0)]
    got = []
    try:
        for ux, uy in volts:
            master.sample({"u_x": ux, "u_y": uy})
            got.append((ds.inputs["x"].counts, ds.inputs["y"].counts))
    finally:
        master.close()
        node.terminate()
        out, err = node.communicate(timeout=10)
    status = json.loads(out.strip().splitlines()[-1])
    assert status["syncs"] == len(volts) and status["rejected"] == {}
    # the same commands, in process: the counts the bus carried are the plant's, sample by sample
    plant = load_virtual_rig("cnc-virtual").build(schema)
    want = []
    for k, (ux, uy) in enumerate(volts):
        if k:
            plant.step()
        want.append(plant.counts())
        plant.apply_command("CNC_DAC", (round(ux / (10 / 32767)) * (10 / 32767), round(uy / (10 / 32767)) * (10 / 32767)))
    assert got == want
    assert any(c != 0 for c, _ in got[100:])      # it moved
    assert ds.dispatcher.total_rejected == 0


def test_another_process_reads_the_virtual_fef(schema, shm_name):
    over = [f'transport.name="{shm_name}"']
    rig = load_rig("fef-virtual", over)
    ds = rig.drivers.build(schema)
    node = start_virtual("fef", "fef-virtual", over, "devices.pmac.start_delay_s=0.1")
    master = LockstepMaster(rig, ds, ["ram", "force", "pmac"])
    states = set()
    try:
        for k in range(500):
            if k == 1:                       # what the gateway sends when a run starts
                st = ds.program_start
                st.start(k)
                master.bus.send(*st.frame())
            # a crude force loop, just to move the ram: push while the PMAC asks to extrude
            master.sample({"u_ram": 10.0 if ds.inputs["pmac"].extrude and ds.inputs["force"].force_N < 150 else 0.0})
            states.add(ds.inputs["pmac"].program_state_name)
    finally:
        master.close()
        node.terminate()
        node.communicate(timeout=10)
    assert {"IDLE", "DWELL"} <= states
    assert ds.inputs["force"].force_N > 50.0
    assert ds.inputs["ram"].position_mm > 0.0
    assert not any(ds.stale(master.k - 1))
    # heartbeats of all four FEF nodes were heard; the line sensor reports every 10th sample
    assert set(ds.nodes.nodes) == {3, 4, 5, 6}                  # the rig's declared nodes
    assert all(n.heartbeats > 0 for n in ds.nodes.nodes.values()), {i: n.heartbeats for i, n in ds.nodes.nodes.items()}
    # (this master does not wait for it, so a report may be taken a sample late: counted, not timed)
    assert 49 <= ds.inputs["line"].frames <= 51, ds.inputs["line"].frames
