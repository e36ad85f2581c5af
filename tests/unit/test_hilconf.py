"""The one settings mechanism (units and ranges in field metadata) and the registries."""
from __future__ import annotations

from dataclasses import dataclass

import pytest

from hilconf import Registry, RegistryError, SettingsError, describe, help_text, load, parse_pairs, setting


@dataclass(frozen=True)
class Demo:
    """A demo."""

    gain_V_per_mm: float = setting(2.0, unit="V/mm", minval=0.0, maxval=10.0, doc="a gain")
    n: int = setting(3, minval=1)
    mode: str = setting("a", choices=("a", "b"))
    axes: tuple[str, ...] = setting(("x",), choices=("x", "y"))
    limit_N: float | None = setting(None, unit="N", above=0.0)
    table: dict = setting({})

    def __post_init__(self):
        if self.n > 5 and self.mode == "a":
            raise SettingsError("n", "mode a allows at most 5")


@dataclass(frozen=True)
class Needs:
    rate_hz: float = setting(unit="Hz", above=0.0)


def test_load_converts_and_checks_each_field():
    d = load(Demo, {"gain_V_per_mm": 3, "axes": ["x", "y"], "limit_N": 5}, "sec")
    assert d.gain_V_per_mm == 3.0 and isinstance(d.gain_V_per_mm, float)
    assert d.axes == ("x", "y") and d.limit_N == 5.0
    assert Demo().table == {} and Demo().table is not Demo().table


@pytest.mark.parametrize("data, key, text", [
    ({"gain_V_per_mm": 11.0}, "sec.gain_V_per_mm", "11.0 V/mm is above the maximum 10.0 (allowed >= 0 and <= 10)"),
    ({"gain_V_per_mm": "2"}, "sec.gain_V_per_mm", "expected a number"),
    ({"gain_V_per_mm": float("nan")}, "sec.gain_V_per_mm", "must be finite"),
    ({"n": 1.5}, "sec.n", "expected an integer"),
    ({"n": True}, "sec.n", "expected an integer"),
    ({"mode": "c"}, "sec.mode", "allowed: a, b"),
    ({"axes": ["z"]}, "sec.axes[0]", "allowed: x, y"),
    ({"limit_N": 0.0}, "sec.limit_N", "allowed > 0"),
    ({"gain": 1.0}, "sec.gain", "unknown key; allowed here: gain_V_per_mm"),
    ({"n": 6}, "sec.n", "mode a allows at most 5"),
])
def test_bad_values_are_refused_with_key_and_what_is_allowed(data, key, text):
    with pytest.raises(SettingsError) as e:
        load(Demo, data, "sec")
    assert e.value.key == key and text in str(e.value)


def test_required_setting():
    with pytest.raises(SettingsError, match="rate_hz: is required"):
        load(Needs, {})
    assert load(Needs, {"rate_hz": 2}).rate_hz == 2.0


def test_parse_pairs_reads_toml_values_and_names_the_flag():
    d = parse_pairs(Demo, ["gain_V_per_mm=4", "mode=b", "axes=['y']", "table={x = 1}"])
    assert (d.gain_V_per_mm, d.mode, d.axes, d.table) == (4.0, "b", ("y",), {"x": 1})
    with pytest.raises(SettingsError, match=r"--set gain_V_per_mm: -1.0 V/mm is below the minimum 0.0"):
        parse_pairs(Demo, ["gain_V_per_mm=-1"])
    with pytest.raises(SettingsError, match="not KEY=VALUE"):
        parse_pairs(Demo, ["gain"])
    with pytest.raises(SettingsError, match="unknown setting; allowed: axes, gain_V_per_mm"):
        parse_pairs(Demo, ["gian=1"])


def test_describe_states_units_and_ranges():
    rows = {r["name"]: r for r in describe(Demo)}
    assert rows["gain_V_per_mm"]["unit"] == "V/mm" and rows["gain_V_per_mm"]["range"] == ">= 0 and <= 10"
    assert rows["mode"]["range"] == "one of a, b"
    assert "[V/mm]; >= 0 and <= 10  a gain" in help_text(Demo)
    assert describe(Needs)[0]["default"] == "(required)"


def test_check_hook_completes_from_context():
    @dataclass(frozen=True)
    class WithRig:
        outputs: tuple[str, ...] = setting(())

        def check(self, rig_outputs, path):
            if any(o not in rig_outputs for o in self.outputs):
                raise SettingsError(f"{path}.outputs", f"allowed: {', '.join(rig_outputs)}")
            return WithRig(self.outputs or tuple(rig_outputs))

    assert load(WithRig, {}, "s", ("u_x", "u_y")).outputs == ("u_x", "u_y")
    with pytest.raises(SettingsError, match="s.outputs: allowed: u_x"):
        load(WithRig, {"outputs": ["u_z"]}, "s", ("u_x",))


def test_registry():
    r = Registry("widget")

    @r.register("a")
    class A:
        """Makes a's."""

    r.add("lazy", "json:dumps")
    assert r.names() == ["a", "lazy"] and r.get("a") is A and r.help("a") == "Makes a's"
    import json
    assert r.get("lazy") is json.dumps
    with pytest.raises(RegistryError, match="no widget 'b'; known: a, lazy"):
        r.get("b")
    with pytest.raises(RegistryError, match="registered twice"):
        r.add("a", object())


def test_every_controller_is_registered_and_its_settings_declared():
    from controllers.registry import discover
    reg = discover()
    assert {"playback", "pid", "force", "hierarchical", "decentralized", "ccc"} <= set(reg.names())
    for name in reg:
        cls = reg.get(name)
        assert cls.name == name
        rows = describe(cls.Settings)
        assert rows, name
        # every number states its range where it is declared
        assert all(r["range"] != "any" for r in rows if r["type"] in ("number", "integer")), name


def test_machines_registry_checks_rigs_and_virtual_twins():
    from drivers.errors import ConfigError
    from drivers.machines import MACHINES, need
    from gateway.config import load_rig
    from virtual_hw.machines import VIRTUAL
    import virtual_hw.config  # noqa: F401 - registers the twins

    assert MACHINES.names() == ["cnc", "fef"] and VIRTUAL.names() == ["cnc", "fef"]
    fef = load_rig("fef-virtual")
    kinds = {s.name: s.kind for s in fef.drivers.specs}
    need("fef", kinds, "x")
    with pytest.raises(ValueError, match=r"needs a cnc rig \(two-axis table-top CNC\); this rig lacks x \(encoder\)"):
        need("cnc", kinds, "a contour run")
    with pytest.raises(ConfigError, match="rig.machine: 'lathe' is not allowed; allowed: cnc, fef"):
        load_rig("cnc-virtual", ["rig.machine=\"lathe\""])


def test_stop_on_signals_asks_the_loop_to_stop_and_restores_the_handlers():
    import os
    import signal

    from hilconf.signals import StopOnSignals

    before = signal.getsignal(signal.SIGTERM)
    called = []
    with StopOnSignals(lambda: called.append(1)) as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested and called == [1]
    assert signal.getsignal(signal.SIGTERM) is before


def test_loop_cost_reports_per_sample_figures_over_its_span():
    import time

    from hilconf.procstats import LoopCost
    c = LoopCost()
    assert c.report(10) is None and not c.started
    import os
    import subprocess
    import sys
    cpu = min(os.sched_getaffinity(0))
    mask = os.sched_getaffinity(0)
    # a busy sibling on our CPU: the kernel must preempt one of us for the other while we spin
    sibling = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        os.sched_setaffinity(sibling.pid, {cpu})
        time.sleep(0.05)                          # the sibling is up and spinning
        os.sched_setaffinity(0, {cpu})
        c.start(0)
        for _ in range(30):                       # 30 blocking waits: each one voluntary switch
            time.sleep(0.001)
        t_end = time.process_time() + 0.02
        while time.process_time() < t_end:        # 20 ms of CPU over "100 samples", sharing the CPU
            pass
        c.stop(100)
    finally:
        os.sched_setaffinity(0, mask)
        sibling.kill()
        sibling.wait(5)
    r = c.report()
    assert c.ended and r["samples"] == 100
    assert 150 <= r["cpu_us"] <= 2000 and r["cpu_us"] == pytest.approx(r["user_us"] + r["sys_us"], abs=0.2)
    assert r["wall_us"] >= 200 + r["cpu_us"] * 0.5          # the sleeps' 30 ms and the shared CPU
    assert r["wakeups"] >= 0.3                                 # 30 sleeps over 100 samples, at least
    assert r["preempted"] > 0                                  # the sibling took the CPU from us
    c.resume()                                    # samples came again: the span goes on
    assert not c.ended and c.report(200)["samples"] == 200


def test_two_threads_writing_one_artifact_at_once_both_succeed_and_leave_a_whole_file(tmp_path):
    """Paper II's corner phases run on two threads of one process and may build the same gain
    table at once: each thread writes its own temporary (a shared one was renamed away under the
    other: FileNotFoundError), the file in place is one of the two, whole."""
    import threading
    import time

    import numpy as np

    from hilconf.artifacts import write_atomic
    target = tmp_path / "a.npz"
    errors, gate = [], threading.Barrier(2, timeout=10)

    def slow_write(tmp, v):
        np.savez(tmp, table=np.full(20000, v))
        time.sleep(0.005)                 # a build takes a while: the other thread writes meanwhile

    def build(v):
        try:
            for _ in range(10):
                gate.wait()
                write_atomic(target, lambda tmp: slow_write(tmp, v))
        except Exception as exc:          # noqa: BLE001 - the failure is the test's verdict
            errors.append(exc)
            gate.abort()                  # the other thread stops waiting for this one
    threads = [threading.Thread(target=build, args=(v,)) for v in (1.0, 2.0)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert errors == []
    table = np.load(target)["table"]
    assert len(table) == 20000 and len(set(table.tolist())) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]       # no temporary left behind
