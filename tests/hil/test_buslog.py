"""The bus log (issue 13): a CNC run's frames, written by the gateway through python-can's logger,
read back with python-can and with cantools, give the record's encoder counts sample for sample;
``hil wire replay`` decodes the same log through the drivers to the record's values."""
import json
import subprocess
import sys

import can
import cantools
import numpy as np
import pytest
from cantools import logreader

from drivers.encoder import CNC_RESOLUTION_MM
from drivers.schema import DEFAULT_DBC
from experiments.paper1.run import RunSpec, run
from hiltools.records import load

pytestmark = pytest.mark.hil
SYNC, ENCODER = 0x080, 0x181


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("buslog")
    m = run(RunSpec(contour="diamond", size_mm=2.0, q=1e-3, q_b=0.1, record=str(d / "run.h5"),
                    bus_log=str(d / "run.log")))
    assert m["faults"] == []
    return d / "run.h5", d / "run.log"


def loop_frames(frames):
    """(id, data, is_rx) from the loop's SYNC(0) on (the last SYNC(0) before SYNC(1): the join
    sends SYNC(0) until the devices answer)."""
    syncs = [i for i, (fid, data, _rx) in enumerate(frames) if fid == SYNC]
    start = syncs[0]
    for i in syncs:
        if frames[i][1][0] != 0:
            break
        start = i
    return frames[start:]


def counts_per_sample(frames, decode):
    """x, y counts of each sample's encoder answer (exactly one per sample in lockstep)."""
    out, answered = [], True
    for fid, data, rx in loop_frames(frames):
        if fid == SYNC:
            assert answered, "a sample without an encoder answer"
            answered = False
        elif fid == ENCODER and rx:
            assert not answered, "two encoder answers to one SYNC"
            answered = True
            out.append(decode(data))
    return np.array(out)


def record_counts(record):
    r = load(record)
    names = r["signal_names"]
    xy = r["signals"][:, [names.index("x_mm"), names.index("y_mm")]]
    return np.rint(xy / CNC_RESOLUTION_MM).astype(np.int64), r


def test_python_can_reads_the_records_encoder_counts(logged_run):
    record, log = logged_run
    frames = [(m.arbitration_id, bytes(m.data), m.is_rx) for m in can.LogReader(str(log))]
    db = cantools.database.load_file(str(DEFAULT_DBC))
    msg = db.get_message_by_frame_id(ENCODER)
    got = counts_per_sample(frames, lambda d: [msg.decode(d)["x_counts"], msg.decode(d)["y_counts"]])
    want, r = record_counts(record)
    assert len(got) == len(want) == len(r["k"]) > 500
    np.testing.assert_array_equal(got, want)
    assert np.ptp(want[:, 0]) > 10_000         # the axes moved: the comparison is not of zeros


def test_cantools_reads_the_records_encoder_counts(logged_run):
    """cantools' own candump -L parser and its CLI (`cantools decode rig.dbc < LOG`)."""
    record, log = logged_run
    db = cantools.database.load_file(str(DEFAULT_DBC))
    with open(log) as fh:
        frames = [(f.frame_id, f.data, line.rstrip().endswith(" R"))
                  for line, f in logreader.Parser(fh).iterlines() if f is not None]
    msg = db.get_message_by_frame_id(ENCODER)
    got = counts_per_sample(frames, lambda d: [msg.decode(d)["x_counts"], msg.decode(d)["y_counts"]])
    want, _ = record_counts(record)
    np.testing.assert_array_equal(got, want)
    cli = subprocess.run([sys.executable, "-m", "cantools", "decode", str(DEFAULT_DBC)], stdin=open(log),
                         capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert cli.stdout.count("CNC_ENCODER(") >= len(want)
    assert f"x_counts: {want[-1, 0]} counts" in cli.stdout


def test_wire_replay_decodes_the_log_to_the_record(logged_run, capsys, monkeypatch):
    from hiltools import command
    monkeypatch.setattr(command, "_setup_logging", lambda verbose: None)   # (the process's logging stays pytest's)
    main = command.main
    record, log = logged_run
    assert main(["wire", "replay", str(log), "--rig", "cnc-virtual", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    r = load(record)
    names = r["signal_names"]
    assert res["samples"] == len(r["k"]) and res["rejected"] == {} and res["skipped_slots"] == 0
    for col in ("x_mm", "y_mm", "x_mm_s", "y_mm_s"):
        np.testing.assert_array_equal([row[col] for row in res["rows"]], r["signals"][:, names.index(col)])
    np.testing.assert_allclose([[row["u_x_V"], row["u_y_V"]] for row in res["rows"]], r["applied"], atol=1e-12)
    assert main(["wire", "replay", str(log), "--rig", "cnc-virtual", "--every", "100"]) == 0
    plain = capsys.readouterr().out
    assert "x_mm" in plain.splitlines()[0] and f"{len(r['k'])} samples on rig cnc-virtual" in plain
