"""``hil record export``: CSV, MAT and MF4 files load with numpy, scipy and asammdf with the
record's values and units (issue 13)."""
import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.io

from gateway.recorder import Recorder
from hiltools.export import ExportError, export
from hiltools.records import load

N = 257


@pytest.fixture
def record(tmp_path):
    path = tmp_path / "run.h5"
    rec = Recorder(path, ["x_mm", "x_mm_s", "load_N"], ["mm", "mm/s", "N"], ["u_x"],
                   {"rig": json.dumps({"rig": {"name": "test-rig"}}), "software_version": "0.test", "mode": "lockstep",
                    "schema_version": "3", "sample_period_s": 1e-3, "rig_name": "test-rig"})
    rec.trace_names(["e_contour_um", "force_ref_N"])
    for k in range(N):
        missed = k % 50 == 7
        rec.append(k, k * 1e-3, [0.1 * k + 1e-7, math.sin(k / 9), math.nan if k < 3 else 30.0 + k / 7],
                   [math.nan] if missed else [math.cos(k / 5)], [0.99 * math.cos(k / 5)], 4 if k > 200 else 0,
                   int(k % 11 == 0), missed, 0.5 + k * 1.1e-3, 12.5, math.nan if missed else 250.0 + k, 0, 0,
                   [k / 3, 30.0 - k / 100])
    rec.event(201, "force_limit", "load 58.7 N over the limit of 58 N", True)
    rec.close()
    return path


def test_csv_loads_with_numpy_with_the_records_values_and_units(record, tmp_path):
    out = export(record, "csv")
    assert out == record.with_suffix(".csv")
    with open(out) as fh:
        rows = list(csv.reader(fh))
    names, units = rows[0], rows[1]
    data = np.loadtxt(out, delimiter=",", skiprows=2)
    r = load(record)
    assert data.shape == (N, len(names))
    col = {n: data[:, i] for i, n in enumerate(names)}
    unit = dict(zip(names, units))
    np.testing.assert_array_equal(col["k"], r["k"])
    np.testing.assert_array_equal(col["x_mm"], r["signals"][:, 0])            # bit for bit (repr of doubles)
    np.testing.assert_array_equal(col["load_N"], r["signals"][:, 2])           # NaN where absent
    np.testing.assert_array_equal(col["u_x_requested_V"], r["requested"][:, 0])
    np.testing.assert_array_equal(col["e_contour_um"], r["trace"][:, 0])
    assert (unit["t_s"], unit["x_mm"], unit["x_mm_s"], unit["load_N"], unit["u_x_applied_V"], unit["e_contour_um"],
            unit["force_ref_N"]) == ("s", "mm", "mm/s", "N", "V", "um", "N")
    assert col["faults"][-1] == 4 and np.isnan(col["turnaround_us"][7])
    meta = json.loads(out.with_suffix(".meta.json").read_text())
    assert meta["rig_name"] == "test-rig" and meta["fault_bits"]["force_limit"] > 0
    ev = list(csv.DictReader(open(out.with_suffix(".events.csv"))))
    assert ev == [{"k": "201", "kind": "force_limit", "detail": "load 58.7 N over the limit of 58 N", "latched": "1"}]


def test_mat_loads_with_scipy_with_the_records_values_and_units(record, tmp_path):
    out = export(record, "mat", tmp_path / "matlab.mat")
    m = scipy.io.loadmat(out, squeeze_me=True, struct_as_record=False)
    r = load(record)
    np.testing.assert_array_equal(m["x_mm_s"], r["signals"][:, 1])
    np.testing.assert_array_equal(m["u_x_applied_V"], r["applied"][:, 0])
    np.testing.assert_array_equal(m["force_ref_N"], r["trace"][:, 1])
    assert m["units"].x_mm_s == "mm/s" and m["units"].load_N == "N" and m["units"].t_s == "s"
    assert m["meta"].mode == "lockstep" and m["meta"].software_version == "0.test"
    assert m["events"].kind == "force_limit" and m["events"].k == 201


def test_mf4_loads_with_asammdf_with_the_records_values_and_units(record, tmp_path):
    from hilconf import deferred
    MDF = deferred.load("asammdf").MDF            # (kept out of python-can's import)
    out = export(record, "mf4")
    r = load(record)
    with MDF(out) as mdf:
        s = mdf.get("x_mm")
        assert s.unit == "mm"
        np.testing.assert_array_equal(s.samples, r["signals"][:, 0])
        np.testing.assert_array_equal(s.timestamps, r["t_s"])
        assert mdf.get("load_N").unit == "N" and mdf.get("u_x_applied_V").unit == "V"
        assert list(mdf.get("event_kind").samples) == [b"force_limit"]


def test_bad_exports_are_refused_and_nothing_is_replaced(record, tmp_path):
    with pytest.raises(ExportError, match="allowed: csv, mat, mf4"):
        export(record, "xlsx")
    with pytest.raises(ExportError, match=r"must end in \.mat"):
        export(record, "mat", tmp_path / "x.csv")
    with pytest.raises(ExportError, match="does not exist"):
        export(record, "csv", tmp_path / "nowhere" / "x.csv")
    with pytest.raises(ExportError, match="cannot be read as a record"):
        export(tmp_path / "missing.h5", "csv")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    keep = tmp_path / "junk.csv"
    keep.write_text("an older export\n")
    with pytest.raises(ExportError):
        export(tmp_path / "junk.h5", "csv")
    assert keep.read_text() == "an older export\n"
    r = subprocess.run([sys.executable, "-m", "hiltools", "record", "export", str(record), "--to", "mat",
                        "--out", str(tmp_path / "a.csv")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "must end in .mat" in r.stderr
