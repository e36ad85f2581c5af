import json
import subprocess
import sys

import pytest


def hil(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "gateway.cli", *args], capture_output=True, text=True, timeout=timeout)


def test_bench_codec_prints_json_with_us_per_sample():
    r = hil("bench", "codec", "--json", "--samples", "300")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    for key in ("us_per_sample", "us_per_sample_cnc", "us_per_sample_fef", "cantools_us_per_sample_cnc"):
        assert res[key] > 0
    assert res["us_per_sample"] == max(res["us_per_sample_cnc"], res["us_per_sample_fef"])


def test_rigs_show_resolves_the_transport():
    r = hil("rigs", "show", "cnc-socketcan", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["transport"]["interface"] == "socketcan" and d["transport"]["channel"] == "can0"
    assert d["bus_load"]["within_half"] is True


def test_rigs_lists_every_rig():
    out = hil("rigs").stdout
    assert all(n in out for n in ("cnc-virtual", "cnc-socketcan", "fef-virtual", "fef-socketcan"))


def test_bad_set_is_refused_with_exit_2():
    r = hil("rigs", "show", "cnc-virtual", "--set", "drivers.x.resolution_mm=0")
    assert r.returncode == 2
    assert "drivers.x.resolution_mm" in r.stderr and "greater than 0" in r.stderr


def test_wire_selftest_across_two_processes():
    r = hil("wire", "selftest", "--json", "--samples", "200")
    res = json.loads(r.stdout)
    assert r.returncode == 0 and res["ok"], res
    assert res["rejected"] == res["rejected_expected"]


def test_schema_command():
    d = json.loads(hil("schema", "--json").stdout)
    assert {m["name"] for m in d["messages"]} >= {"SYNC", "CNC_DAC", "PMAC_FEED", "NODE_STATUS"}
    assert all(v["within_half"] for v in d["bus_load"].values())
