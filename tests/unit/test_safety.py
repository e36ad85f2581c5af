"""The safety supervisor, rule by rule: each trips when it should, and not otherwise."""
import math

import numpy as np
import pytest

from drivers.config import Section
from drivers.errors import ConfigError
from gateway.config import load_rig
from gateway.safety import FAULT_BITS, SafetyConfig, SafetySupervisor


def supervised(schema, rig_name, *overrides):
    """A safety supervisor over a rig's freshly built drivers (10 V limits, 0 V safe)."""
    rig = load_rig(rig_name, list(overrides))
    ds = rig.drivers.build(schema)
    outs = tuple(ds.dacs)
    return SafetySupervisor(rig.safety, outs, {n: 10.0 for n in outs}, {n: 0.0 for n in outs}, ds.inputs), ds


def slew_rig(tmp_path, table: str) -> str:
    """cnc-virtual's rig file with a ``[safety.slew_limit]`` table of these lines (a path)."""
    from gateway.config import rig_path
    p = tmp_path / "cnc-slew.toml"
    p.write_text(rig_path("cnc-virtual").read_text() + "\n[safety.slew_limit]\n" + table + "\n")
    return str(p)


@pytest.fixture
def cnc(schema):
    return supervised(schema, "cnc-virtual")


@pytest.fixture
def fef(schema):
    return supervised(schema, "fef-virtual")


def feed(ds, k, x=0.0, y=0.0, dx=0.0, dy=0.0):
    """Put encoder readings into the CNC drivers as if frames of sample k had come."""
    for name, pos, vel in (("x", x, dx), ("y", y, dy)):
        e = ds.inputs[name]
        e.position_mm, e.velocity_mm_s, e.last_k = pos, vel, k


def test_commands_pass_unchanged_when_all_is_well(cnc):
    sup, ds = cnc
    for k in range(50):
        feed(ds, k, dx=5.0)
        assert sup.check(k, [1.5, -2.0]) == [1.5, -2.0]
    assert sup.latched == {} and sup.events == [] and sup.faults_word == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_is_a_controller_error_every_output_safe(cnc, bad):
    """A command value that is not finite is the controller's failure (NaN is what a dict command
    naming no output of the rig becomes): controller_error latches, every output safe."""
    sup, ds = cnc
    feed(ds, 0)
    assert sup.check(0, [bad, 3.0]) == [0.0, 0.0]
    assert [e.kind for e in sup.events] == ["controller_error", "non_finite"]
    assert list(sup.latched) == ["controller_error"] and "u_x = " in sup.latched["controller_error"].detail
    feed(ds, 1)
    assert sup.check(1, [1.0, 3.0]) == [0.0, 0.0]     # latched: held until a reset
    assert sup.reset(2)["cleared"] == ["controller_error"]
    feed(ds, 2)
    assert sup.check(2, [0.0, 0.0]) == [0.0, 0.0] and not sup.latched


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_refused_alone_where_the_rig_says_so(schema, bad):
    """``[safety.controller_error] non_finite = false``: only that output is refused and held safe."""
    sup, ds = supervised(schema, "cnc-virtual", "safety.controller_error.non_finite=false")
    feed(ds, 0)
    assert sup.check(0, [bad, 3.0]) == [0.0, 3.0]
    assert [e.kind for e in sup.events] == ["non_finite"] and not sup.latched
    feed(ds, 1)
    sup.check(1, [bad, 3.0])
    assert len(sup.events) == 1                      # one event per run of bad values, not per sample


def test_a_controller_that_says_it_failed_latches_controller_error(cnc):
    sup, ds = cnc
    feed(ds, 0)
    sup.failed(0, "controller", "controller 'pid': KeyError: 'x'")
    assert sup.check(0, [1.0, 1.0]) == [0.0, 0.0] and "KeyError" in sup.latched["controller_error"].detail


def test_commands_clamp_to_10_V(cnc):
    sup, ds = cnc
    feed(ds, 0)
    assert sup.check(0, [12.0, -15.0]) == [10.0, -10.0]
    assert sup.clipped == [True, True] and {e.kind for e in sup.events} == {"clamped"}
    feed(ds, 1)
    assert sup.check(1, [9.99, -10.0]) == [9.99, -10.0] and sup.clipped == [False, False]


def test_watchdog_trips_after_N_missed_commands_not_before(cnc):
    sup, ds = cnc
    N = sup.cfg.watchdog_samples
    feed(ds, 0)
    sup.check(0, [2.0, 1.0])
    H = sup.hold_samples
    for k in range(1, N):
        feed(ds, k)
        u = sup.check(k, None)
        if k <= H:
            assert u == [2.0, 1.0]                   # the last command holds for hold_command_samples
        else:                                        # then ramps to safe (0.5 V a sample), no fault
            assert u == [max(0.0, 2.0 - 0.5 * (k - H)), max(0.0, 1.0 - 0.5 * (k - H))]
        assert "watchdog" not in sup.latched
    feed(ds, N)
    assert sup.check(N, None) == [0.0, 0.0]
    assert "watchdog" in sup.latched and sup.faults_word & FAULT_BITS["watchdog"]
    feed(ds, N + 1)
    assert sup.check(N + 1, [2.0, 1.0]) == [0.0, 0.0]   # a controller that comes back: still safe
    assert sup.reset(N + 1)["cleared"] == ["watchdog"] and sup.take_resumed(N + 2)
    # ... until the fault is reset; then each output ramps from 0 V at 500 V/s (0.5 V a sample)
    got = []
    for k in range(N + 2, N + 7):
        feed(ds, k)
        got.append(sup.check(k, [2.0, 1.0]))
    assert got == [[0.5, 0.5], [1.0, 1.0], [1.5, 1.0], [2.0, 1.0], [2.0, 1.0]]
    assert not sup.take_resumed(N + 7)                   # told once


def test_a_reset_releases_outputs_only_to_the_resumed_controllers_commands(cnc):
    """The reset comes while sample k is served; the controller hears ``resumed`` with sample k+1.
    Its commands until then were made while it took its outputs for applied (a PID wound to 10 V):
    the outputs stay safe through them (``held`` says ``resuming``), and the first command for k+1
    or later slews from 0 V. A late one (none for k+1) keeps them safe one more sample, and the
    next sample says ``resumed`` again (a controller that lost the k+1 sample re-initialises too)."""
    sup, ds = cnc
    N = sup.cfg.watchdog_samples
    for k in range(N + 1):
        feed(ds, k)
        sup.check(k, None)
    assert "watchdog" in sup.latched
    k = N + 1
    feed(ds, k)
    assert sup.reset(k)["cleared"] == ["watchdog"]
    assert sup.held == {"u_x": "resuming", "u_y": "resuming"}   # what hil reset's reply shows
    assert sup.check(k, [10.0, -10.0]) == [0.0, 0.0]            # made before the controller was told
    assert sup.held == {"u_x": "resuming", "u_y": "resuming"}
    assert sup.take_resumed(k + 1)
    feed(ds, k + 1)
    assert sup.check(k + 1, None) == [0.0, 0.0]                 # its command for k+1 is late
    assert sup.take_resumed(k + 2)                               # (said again: the k+1 sample may be lost)
    got = []
    for kk in range(k + 2, k + 6):
        feed(ds, kk)
        got.append(sup.check(kk, [1.2, -0.3]))
    assert got == [[0.5, -0.3], [1.0, -0.3], [1.2, -0.3], [1.2, -0.3]] and sup.held == {}
    assert not sup.take_resumed(k + 6)                          # released: said no more


def test_no_controller_is_safe_but_not_a_fault(cnc):
    sup, ds = cnc
    for k in range(100):
        feed(ds, k)
        assert sup.check(k, None, controlled=False) == [0.0, 0.0]
    assert sup.latched == {}


def test_speed_interlock(cnc):
    """The vector speed of the axes over their frames' time (10 samples): 24.04 mm/s is allowed,
    25.46 mm/s above 25.4 trips within the window."""
    sup, ds = cnc
    x = 0.0
    for k in range(40):
        feed(ds, k, x=x, y=x)
        assert sup.check(k, [1.0, 1.0]) == [1.0, 1.0]
        x += 17.0e-3                                  # 17 mm/s each axis: 24.04 mm/s
    for k in range(40, 51):
        feed(ds, k, x=x, y=x)
        sup.check(k, [1.0, 1.0])
        x += 18.0e-3                                  # 18 mm/s each: 25.46 mm/s > 25.4
        if "speed_limit" in sup.latched:
            break
    assert "speed_limit" in sup.latched and k <= 50 and "over 10 samples" in sup.latched["speed_limit"].detail
    assert sup.check(k + 1, [1.0, 1.0]) == [0.0, 0.0]


@pytest.mark.parametrize("watched", [True, False])
def test_a_node_that_catches_up_is_no_overspeed(cnc, watched):
    """x moves at 18.8 mm/s (the drive's most at 10 V). Its node answers 6 SYNCs late for a while
    (frames taken for sample k hold the position of k - 6; its heartbeats, every 10 samples, say
    lag 6), then catches up (its next heartbeat comes up to 9 samples later): one sample's step
    covers 7 periods (a 1-sample difference reads 132 mm/s). Over the window, with the spread of the
    node's recent lags allowed, nothing trips; without the allowance (the mechanism switched off)
    the window alone reads ~30 mm/s and trips."""
    sup, ds = cnc
    if watched:
        sup.watch_nodes(ds.nodes, ds.input_nodes)
    node = ds.input_nodes["x"][0]
    v = 18.8e-3                                       # mm per sample
    for k in range(300):
        lag = 6 if 100 <= k < 205 else 0
        if k % 10 == node % 10:                      # its heartbeat, answering SYNC(k - lag)
            ds.nodes.on_heartbeat(ds.nodes.nodes[node], (node, 1, 0, (k - lag) & 0xFF), k)
        feed(ds, k, x=v * (k - lag))
        sup.check(k, [10.0, 0.0])
        if "speed_limit" in sup.latched:
            break
    if watched:
        assert not sup.latched, sup.latched
    else:
        assert "speed_limit" in sup.latched and 205 <= k < 215, k


def test_an_overspeed_is_caught_while_a_node_lags_steadily(cnc):
    """A steady lag shifts every frame alike: no allowance, full sensitivity. x at 31.75 mm/s
    (25 % over the limit) with its node 3 samples late throughout trips within the window."""
    sup, ds = cnc
    sup.watch_nodes(ds.nodes, ds.input_nodes)
    node = ds.input_nodes["x"][0]
    for k in range(60):
        if k % 10 == node % 10:
            ds.nodes.on_heartbeat(ds.nodes.nodes[node], (node, 1, 0, (k - 3) & 0xFF), k)
        feed(ds, k, x=31.75e-3 * (k - 3))
        sup.check(k, [10.0, 0.0])
        if "speed_limit" in sup.latched:
            break
    assert "speed_limit" in sup.latched and k <= 12, k


def test_soft_limit_stops_and_then_lets_only_inward_moves(schema):
    # (the positions below are placed, not driven to: the speed limit is lifted out of the way)
    sup, ds = supervised(schema, "cnc-virtual", "safety.table_speed.max_mm_s=10000")
    feed(ds, 0, x=59.9)
    assert sup.check(0, [1.0, 0.5]) == [1.0, 0.5]
    feed(ds, 1, x=60.1)
    assert sup.check(1, [1.0, 0.5]) == [0.0, 0.0]
    assert "soft_limit:x" in sup.latched
    assert sup.reset(2)["cleared"] == ["soft_limit:x"] and sup.take_resumed(2)   # (sample 2 tells the controller)
    feed(ds, 2, x=60.1)                               # still outside after the reset:
    assert sup.check(2, [1.0, 0.5]) == [0.0, 0.5]     # outward refused, y free
    assert "soft_limit:x" not in sup.latched and sup.events[-1].kind == "outward_blocked"
    feed(ds, 3, x=60.05)
    assert sup.check(3, [-1.0, 0.5]) == [-0.5, 0.5]   # inward allowed (ramping from 0 V after the reset)
    feed(ds, 4, x=60.01)
    assert sup.check(4, [-1.0, 0.5]) == [-1.0, 0.5]
    feed(ds, 5, x=59.0)                               # inside, then out again: latches again
    assert sup.check(5, [1.0, 0.5]) == [1.0, 0.5]
    feed(ds, 6, x=60.2)
    assert sup.check(6, [1.0, 0.5]) == [0.0, 0.0] and "soft_limit:x" in sup.latched


def test_stale_sensor_puts_the_outputs_it_feeds_safe(cnc):
    sup, ds = cnc
    limit = ds.inputs["x"].stale_after_samples
    sup.silent["x"] = limit - 1
    feed(ds, 0)
    assert sup.check(0, [1.0, 2.0]) == [1.0, 2.0]
    sup.silent["x"] = limit
    assert sup.check(1, [1.0, 2.0]) == [0.0, 2.0]     # only u_x, which x feeds
    assert "stale_sensor:x" in sup.latched
    assert sup.reset(2)["kept"] == {"stale_sensor:x": "x is still silent"}
    sup.silent["x"] = 0
    assert sup.reset(3)["cleared"] == ["stale_sensor:x"]


def set_force(ds, k, force, ram_mm_s=0.0):
    f, r = ds.inputs["force"], ds.inputs["ram"]
    f.force_N, f.last_k = force, k
    r.velocity_mm_s, r.last_k = ram_mm_s, k


def test_force_interlock_within_one_sample_retracts_then_holds_safe(fef):
    sup, ds = fef
    for k, force in enumerate((700.0, 799.0)):        # at rest: nothing to stop, the force itself counts
        set_force(ds, k, force)
        assert sup.check(k, [3.0]) == [3.0]
    set_force(ds, 2, 805.0)
    assert sup.check(2, [3.0]) == [-10.0]             # the same sample the force is seen: retract
    assert [e.kind for e in sup.events][-2:] == ["force_limit", "retract"]
    set_force(ds, 3, 450.0, -2.0)
    assert sup.check(3, [3.0]) == [-10.0]             # still above release_N = 400 N
    assert "still retracting" in sup.reset(3)["kept"]["force_limit"]
    set_force(ds, 4, 390.0, -3.0)
    assert sup.check(4, [3.0]) == [0.0]               # below it: the safe value, latched
    assert "retract ended" in sup.events[-1].detail
    set_force(ds, 5, 300.0)
    assert sup.check(5, [3.0]) == [0.0]
    assert sup.reset(6)["cleared"] == ["force_limit"] and sup.take_resumed(6)
    set_force(ds, 6, 300.0)
    assert sup.check(6, [3.0]) == [0.5]               # released: ramps from the safe value


def test_a_force_fault_again_before_the_resumed_command_retracts(fef):
    """Reset, then (before the resumed controller's first command: none is connected here) the
    force rises past the limit again: the new fault's retract acts, not the waiting outputs' safe
    value (the cold review's catch: the release's hold was applied over the faults' actions)."""
    sup, ds = fef
    set_force(ds, 0, 805.0)
    assert sup.check(0, None, controlled=False) == [-10.0]
    set_force(ds, 1, 300.0)
    sup.check(1, None, controlled=False)
    assert sup.reset(1)["cleared"] == ["force_limit"] and sup.take_resumed(2)
    set_force(ds, 2, 300.0)
    assert sup.check(2, None, controlled=False) == [0.0] and sup.held == {"u_ram": "resuming"}
    set_force(ds, 3, 805.0)
    assert sup.check(3, None, controlled=False) == [-10.0] and sup.held == {"u_ram": "force_limit"}


def test_force_interlock_trips_on_the_force_stopping_would_reach(fef):
    sup, ds = fef
    il = next(i for i in sup.interlocks if i.name == "extrusion_force")
    model = il.s.stopping
    # 3.33 mm/s at 540 N: stopping (1 ms delay, 20 ms drive, retract at -10 V) takes ~24 um, which
    # on a 0.6 mm air layer adds several hundred N
    assert model.travel_mm(3.33, -10.0) == pytest.approx(3.33 * 0.021 - 3.33 * 0.020 * math.log(2.0), rel=1e-9)
    assert model.force_after_N(540.0, 3.33, -10.0) > 800.0 > model.force_after_N(500.0, 3.33, -10.0)
    assert model.force_after_N(500.0, 0.01, -10.0) < 510.0      # at the extrusion speed: a few N
    set_force(ds, 0, 500.0, 0.01)
    assert sup.check(0, [3.0]) == [3.0]
    set_force(ds, 1, 540.0, 3.33)
    assert sup.check(1, [3.0]) == [-10.0]
    assert "would reach" in sup.latched["force_limit"].detail


def test_force_reset_refused_while_the_force_is_high(fef):
    sup, ds = fef
    set_force(ds, 0, 900.0)
    sup.check(0, [1.0])
    set_force(ds, 1, 900.0)
    sup.check(1, [1.0])
    assert "still retracting (force 900 N" in sup.reset(1)["kept"]["force_limit"]


def test_held_outputs_are_named_with_their_fault(fef):
    sup, ds = fef
    set_force(ds, 0, 900.0)
    sup.check(0, [1.0])
    assert sup.held == {"u_ram": "force_limit"}


def test_pmac_feed_interlock(fef):
    sup, ds = fef
    p = ds.inputs["pmac"]
    p.feed_mm_s, p.last_k = 25.5, 0
    assert sup.check(0, [1.0]) == [0.0] and "speed_limit" in sup.latched


def test_a_fault_the_rig_does_not_allow_to_clear_stays(schema):
    sup, ds = supervised(schema, "cnc-virtual", 'safety.resettable=["watchdog"]')
    feed(ds, 0)
    sup.check(0, [0.0, 0.0])
    feed(ds, 1, x=0.03)                               # 30 mm/s
    sup.check(1, [0.0, 0.0])
    assert sup.reset(2)["kept"] == {"speed_limit": "this rig does not allow it to be cleared"}


@pytest.mark.parametrize("table,key", [
    ({"stale_inputs": {"feeds": {"z": ["u_x"]}}}, "safety.stale_inputs.feeds.z"),
    ({"stale_inputs": {"feeds": {"x": ["u_z"]}}}, "safety.stale_inputs.feeds.x"),
    ({"f": {"kind": "force_limit", "input": "x", "max_N": 800.0}}, "safety.f.input"),
    ({"f": {"kind": "force_limit", "input": "forces", "max_N": 100.0, "component": "w"}}, "safety.f.component"),
    ({"f": {"kind": "force_limit", "input": "forces", "max_N": 100.0, "retract_V": -1.0}}, "safety.f.release_N"),
    ({"travel": {"kind": "soft_limits", "limits_mm": {"x": [5.0, -5.0]}}}, "safety.travel.limits_mm.x"),
    ({"resettable": ["everything"]}, "safety.resettable"),
    ({"watchdog": {"samples": 0}}, "safety.watchdog.samples"),
    ({"watchdog": {"sample": 10}}, "safety.watchdog.sample"),
    ({"v": {"kind": "speed_limit", "inputs": ["forces"], "max_mm_s": 1.0}}, "safety.v.inputs"),
    ({"v": {"kind": "warp_limit"}}, "safety.v.kind"),
    ({"v": {"max_mm_s": 1.0}}, "safety.v.kind"),
    ({"resume_slew_V_per_s": 1e4}, "safety.resume_slew_V_per_s"),
    ({"watchdog_samples": 10}, "safety.watchdog_samples"),
])
def test_safety_settings_are_checked_at_load(table, key):
    inputs = {"x": "encoder", "y": "encoder", "forces": "dynamometer"}
    with pytest.raises(ConfigError) as e:
        SafetyConfig.from_section(Section(table, "safety"), inputs, ("u_x", "u_y"))
    assert e.value.key.startswith(key)


def test_a_force_limit_on_a_dynamometer_component(schema):
    inputs = {"x": "encoder", "forces": "dynamometer"}
    cfg = SafetyConfig.from_section(Section({"tool": {"kind": "force_limit", "input": "forces", "max_N": 100.0}}, "safety"),
                                    inputs, ("u_x",))
    ds = load_rig("cnc-virtual").drivers.build(schema)
    sup = SafetySupervisor(cfg, ("u_x",), {"u_x": 10.0}, {"u_x": 0.0}, {"x": ds.inputs["x"], "forces": ds.inputs["forces"]})
    dyn = ds.inputs["forces"]
    dyn.forces_N, dyn.last_k = (60.0, 79.0, 500.0), 0          # lateral 99.2 N (z is not lateral)
    assert sup.check(0, [1.0]) == [1.0]
    dyn.forces_N, dyn.last_k = (60.0, 81.0, 0.0), 1            # lateral 100.8 N
    assert sup.check(1, [1.0]) == [0.0] and "force_limit" in sup.latched


def test_a_failing_bus_send_is_counted_not_raised(schema, monkeypatch):
    from drivers.errors import TransportError
    from gateway.service import GatewayService
    svc = GatewayService(load_rig("cnc-virtual"), "lockstep")

    class DeadBus:
        def send(self, fid, data):
            raise TransportError("No buffer space available")

    svc.bus = DeadBus()
    for _ in range(5):
        svc._send(0x80, b"\x00")
    assert svc.stats.bus_errors == 5


def test_an_encoder_that_comes_back_elsewhere_is_a_jump_and_stays_held(cnc):
    sup, ds = cnc
    x = ds.inputs["x"]
    for k in range(5):
        feed(ds, k, x=0.357, dx=2.0)
        sup.observe_inputs(k)
        sup.check(k, [1.0, 1.0])
    gap = x.stale_after_samples + 20
    for k in range(5, 5 + gap):                      # x and y silent: the device died
        sup.observe_inputs(k)
        sup.check(k, [1.0, 1.0])
    assert "stale_sensor:x" in sup.latched
    k = 5 + gap
    feed(ds, k, x=0.0, y=0.0)                        # a restarted plant counts from 0
    sup.observe_inputs(k)
    assert [e.kind for e in sup.events if e.kind == "input_jump"] == ["input_jump"]   # x only: y did not move
    assert "-0.3570 mm" in [e for e in sup.events if e.kind == "input_jump"][0].detail
    assert sup.check(k, [1.0, 1.0]) == [0.0, 0.0] and sup.status()["untrusted_inputs"] == ["x"]
    assert set(sup.reset(k)["cleared"]) == {"stale_sensor:x", "stale_sensor:y"} and sup.take_resumed(k + 1)
    assert sup.status()["untrusted_inputs"] == []


def test_an_encoder_that_coasted_is_not_a_jump(cnc):
    sup, ds = cnc
    feed(ds, 0, x=1.0, dx=2.0)
    sup.observe_inputs(0)
    for k in range(1, 80):
        sup.observe_inputs(k)
    feed(ds, 80, x=1.0 + 2.0 * 0.02)                 # 40 um: 2 tau of coasting from 2 mm/s
    sup.observe_inputs(80)
    assert not [e for e in sup.events if e.kind == "input_jump"]


def test_the_built_in_fault_bits_never_move():
    """A record's faults word is read by its bits: the built-in kinds keep theirs whatever the
    import order (a new built-in one takes the next bit; a lab's interlocks take the ones after,
    and the record says which: its ``bits``)."""
    from gateway.safety import FAULT_KINDS
    assert FAULT_KINDS == ("watchdog", "stale_sensor", "force_limit", "speed_limit", "soft_limit", "bus_intrusion",
                           "controller_error", "recorder", "slew_limit", "bus_off", "unclean_restart")
    assert [FAULT_BITS[k] for k in FAULT_KINDS] == [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]


def test_a_command_not_renewed_is_held_a_few_samples_then_ramps_to_safe(cnc):
    """A controller that stops answering at 10 V: the command holds for hold_command_samples (5)
    served samples (slots the gateway skipped are not the controller's misses), then the outputs
    ramp to safe at the resume slew, 0.5 V an update (the DAC held through a skipped slot: more
    would be a step); a command that comes again slews back from there. The watchdog latches later."""
    sup, ds = cnc
    feed(ds, 0)
    assert sup.check(0, [10.0, -4.0]) == [10.0, -4.0]
    for k in (1, 2, 30, 31, 32):                                 # 27 slots skipped by the host: still held
        feed(ds, k)
        assert sup.check(k, None) == [10.0, -4.0]
    feed(ds, 33)
    assert sup.check(33, None) == pytest.approx([9.5, -3.5])
    assert [e.kind for e in sup.events] == ["hold_expired"]
    feed(ds, 40)
    assert sup.check(40, None) == pytest.approx([9.0, -3.0])    # 6 slots later: one step, not a jump
    k = 41
    while sup.last_applied != [0.0, 0.0]:
        feed(ds, k)
        sup.check(k, None)
        k += 1
    assert k == 59 and not sup.latched                          # at safe from 9 V in 18 steps
    feed(ds, k)
    assert sup.check(k, [1.0, 1.0]) == [0.5, 0.5]              # a command again: slewed back to
    feed(ds, k + 1)
    assert sup.check(k + 1, [1.0, 1.0]) == [1.0, 1.0]
    for j in range(k + 2, k + 102):
        feed(ds, j)
        sup.check(j, None)
    assert "watchdog" in sup.latched


def test_a_resume_after_skipped_slots_steps_no_more_than_the_slew(cnc):
    """After a reset the released outputs ramp from safe at 0.5 V an update, whatever slots the
    host skipped between updates (the DAC held its value: counting them as time made a 9 V step)."""
    sup, ds = cnc
    N = sup.cfg.watchdog_samples
    feed(ds, 0)
    sup.check(0, [1.0, 1.0])
    for k in range(1, N + 1):
        feed(ds, k)
        sup.check(k, None)
    assert "watchdog" in sup.latched and sup.reset(N + 1)["cleared"] == ["watchdog"]
    prev = sup.last_applied
    for k in (N + 2, N + 40, N + 41, N + 90):
        feed(ds, k)
        u = sup.check(k, [10.0, -10.0])
        assert max(abs(a - b) for a, b in zip(u, prev)) <= 0.5 + 1e-9, (k, u, prev)
        prev = u


def test_a_resume_ramp_goes_on_through_a_sample_without_a_command(cnc):
    """The ramp after a reset ends where a command meets it, not at a sample that had none: with
    commands every sample through a stale-sensor fault, one late command right after the reset
    (the output held at safe, no gap to slew after) ended the ramp, and the next command, 3.5 V,
    was applied at once (the first runs of `hil bench resume`: 4.97-11.6 V steps)."""
    sup, ds = cnc
    limit = ds.inputs["x"].stale_after_samples
    feed(ds, 0)
    sup.check(0, [3.5, 0.0])
    sup.silent["x"] = limit
    assert sup.check(1, [3.5, 0.0]) == [0.0, 0.0] and "stale_sensor:x" in sup.latched
    sup.silent["x"] = 0
    for k in range(2, 10):                                      # commands go on, u_x held safe
        feed(ds, k)
        assert sup.check(k, [3.5, 0.0]) == [0.0, 0.0]
    assert sup.reset(10)["cleared"] == ["stale_sensor:x"] and sup.take_resumed(10)
    feed(ds, 10)
    assert sup.check(10, None) == [0.0, 0.0]                    # the first sample after it: late
    applied = [[0.0, 0.0]]
    for k in range(11, 25):
        feed(ds, k)
        applied.append(sup.check(k, [3.5, 0.0]))
    steps = np.abs(np.diff(np.array(applied), axis=0))
    assert steps.max() <= 0.5 + 1e-9, steps.max()
    assert applied[-1] == [3.5, 0.0] and sup.gap_slews == 0     # met by the ramp, not a gap's slew


def test_a_command_after_a_gap_slews_from_what_the_dac_held(cnc):
    """After a gap of two or more periods without a command (held samples, slots the host
    skipped), each output slews from what the DAC held at the resume slew (0.5 V an update) until
    it meets the command, and for as many updates as the gap had periods it moves at most that
    even once met: the command's change over the gap (1.2 V after a 13 ms stall while the axis
    moved) and the positions' catching up after it are steps no controller asked for. A window that
    ended while the output was still far from the command released it at once: a 9 V step in a
    10-minute realtime run. One late command, or commands a period apart, apply as they come."""
    sup, ds = cnc
    feed(ds, 0)
    assert sup.check(0, [1.0, 1.0]) == [1.0, 1.0]
    feed(ds, 1)
    assert sup.check(1, [2.0, 0.0]) == [2.0, 0.0]              # one period: as asked
    asked = {5: [3.2, -1.0], 6: [3.2, -1.0], 7: [3.2, -1.0], 8: [4.5, -1.0], 9: [5.0, -1.0]}
    got = []
    for k, c in asked.items():                                  # 3 slots skipped by the host: a gap of 4
        feed(ds, k)
        got.append(sup.check(k, c))
    assert [u[0] for u in got] == pytest.approx([2.5, 3.0, 3.2, 3.7, 5.0])   # met at 7, limited to 8
    assert [u[1] for u in got] == pytest.approx([-0.5, -1.0, -1.0, -1.0, -1.0])
    feed(ds, 10)
    assert sup.check(10, None) == pytest.approx([5.0, -1.0])    # one late command: held,
    feed(ds, 11)
    assert sup.check(11, [4.0, -1.0]) == pytest.approx([4.0, -1.0])   # then as it comes
    for k in range(12, 30):                                     # a long gap (the hold expires),
        feed(ds, k)
        sup.check(k, None)
    out = []
    for k in range(30, 60):                                     # then -10 V asked: a ramp all the way,
        feed(ds, k)                                             # however long the gap's window was
        out.append(sup.check(k, [-10.0, -1.0])[0])
    steps = np.abs(np.diff([sup.safe[0]] + out))
    assert steps.max() <= 0.5 + 1e-9 and out[-1] == -10.0, (steps.max(), out[-1])
    assert sup.gap_slews == 2 and sup.status()["slews_after_gaps"] == 2


def test_a_slew_after_a_short_gap_goes_all_the_way_and_a_swinging_command_is_not_held_for_ever(cnc):
    """After a gap of 4 periods, -8 V asked from 2 V held: the output ramps all the way, 0.5 V an
    update, though the gap's window is 4 updates (a window that released it made a 9 V step). A
    command that keeps swinging +-3 V every sample never meets a slewing output: it is released
    after the updates crossing the range takes (41 at 16-bit codes), and `slewing` says which."""
    sup, ds = cnc
    feed(ds, 0)
    sup.check(0, [2.0, 0.0])
    feed(ds, 1)
    assert sup.check(1, [2.0, 0.0]) == [2.0, 0.0]
    for k in (2, 3, 4):
        feed(ds, k)
        sup.check(k, None)
    out = []
    for k in range(5, 30):
        feed(ds, k)
        out.append(sup.check(k, [-8.0, 0.0])[0])
    steps = np.abs(np.diff([2.0] + out))
    assert steps.max() <= 0.5 + 1e-9 and out[-1] == -8.0, (steps.max(), out)
    for k in (30, 31, 32):                                      # another gap, then the swing
        feed(ds, k)
        sup.check(k, None)
    slewing = []
    for j, k in enumerate(range(33, 83)):
        feed(ds, k)
        sup.check(k, [3.0 if j % 2 else -3.0, 0.0])
        slewing.append(bool(sup.status()["slewing"]))
    assert slewing[0] and not slewing[-1] and sum(slewing) <= sup._resume_updates + 1, sum(slewing)


def test_a_slew_limit_bounds_every_step_but_never_slows_a_faults_safe_action(schema, tmp_path):
    """``[safety.slew_limit]``: an output moves at most max_V_per_s x T an update (2000 V/s: 2 V
    at 1 kHz), through a chattering command too, one event when it begins; a fault latched while
    the output is far from safe steps it there in the same sample."""
    sup, ds = supervised(schema, slew_rig(tmp_path, 'max_V_per_s = 2000\noutputs = ["u_x"]'))
    feed(ds, 0)
    assert sup.check(0, [1.0, 1.0]) == [1.0, 1.0]
    feed(ds, 1)
    assert sup.check(1, [8.0, 8.0]) == pytest.approx([3.0, 8.0])          # u_y is not limited
    feed(ds, 2)
    assert sup.check(2, [8.0, 8.0]) == pytest.approx([5.0, 8.0])
    applied = []
    for k in range(3, 40):                                               # chatter of +-8 V
        feed(ds, k)
        applied.append(sup.check(k, [8.0 if k % 2 else -8.0, 0.0])[0])
    steps = np.abs(np.diff([5.0] + applied))
    assert steps.max() <= 2.0 + 1e-12 and [e.kind for e in sup.events] == ["slew_limited"]
    assert not sup.latched and abs(applied[-1]) > 2.0                    # latch_after_reversals 0: never
    feed(ds, 40)
    assert sup.check(40, [math.nan, 0.0]) == [0.0, 0.0]                 # controller_error: safe at once
    assert "controller_error" in sup.latched


def test_a_command_chattering_against_the_slew_limit_latches_it_and_ramps_to_safe(schema, tmp_path):
    """latch_after_reversals = 5, 1000 V/s (1 V an update): at 4 V, a command chattering 0 <-> 8 V
    reverses against the limit every sample and latches ``slew_limit`` at the 5th reversal, acting
    in that sample (the faults word; the output ramps to safe at the limit, it does not step: not
    an emergency); a reset clears it (the shipped rigs allow it)."""
    sup, ds = supervised(schema, slew_rig(tmp_path, "max_V_per_s = 1000\nlatch_after_reversals = 5"))
    for k in range(6):
        feed(ds, k)
        sup.check(k, [4.0, 0.0])                                  # up to 4 V in 1 V steps: no reversal
    got = []
    for k in range(6, 16):
        feed(ds, k)
        got.append(sup.check(k, [0.0 if k % 2 == 0 else 8.0, 0.0])[0])
        if k == 10:
            assert not sup.latched                                 # 4 reversals
    assert got[:5] == pytest.approx([3.0, 4.0, 3.0, 4.0, 3.0])
    f = sup.latched["slew_limit:u_x"]
    assert f.k == 11 and "5 times in a row" in f.detail
    assert got[5:] == pytest.approx([2.0, 1.0, 0.0, 0.0, 0.0])     # in the latching sample already
    assert sup.faults_word & FAULT_BITS["slew_limit"]
    feed(ds, 16)
    assert sup.reset(16)["cleared"] == ["slew_limit:u_x"]


def chattered_to_a_slew_latch(schema, tmp_path):
    """A supervisor with a slew limit of 1000 V/s latching after 5 reversals, u_x taken to 4 V and
    chattered 0 <-> 8 V until it latched (k = 11); -> (sup, drivers, the last applied)."""
    sup, ds = supervised(schema, slew_rig(tmp_path, "max_V_per_s = 1000\nlatch_after_reversals = 5"))
    for k in range(6):
        feed(ds, k)
        sup.check(k, [4.0, 0.0])
    for k in range(6, 12):
        feed(ds, k)
        u = sup.check(k, [0.0 if k % 2 == 0 else 8.0, 0.0])
    return sup, ds, u


def test_a_fault_latched_over_a_slew_limit_ramp_steps_to_safe(schema, tmp_path):
    """The slew limit's own fault ramps its outputs to safe; a fault that steps to safe latched on
    the same output meanwhile (controller_error) takes it to safe at once; a reset of both, with the
    outputs back at safe, does not count as a reversal (no new latch)."""
    sup, ds, u = chattered_to_a_slew_latch(schema, tmp_path)
    assert "slew_limit:u_x" in sup.latched and u[0] == pytest.approx(2.0)      # ramping to safe
    feed(ds, 12)
    assert sup.check(12, [math.nan, 0.0]) == [0.0, 0.0]                        # stepped, not 1.0
    feed(ds, 13)
    assert set(sup.reset(13)["cleared"]) == {"slew_limit:u_x", "controller_error"}
    for k in range(14, 20):
        feed(ds, k)
        sup.take_resumed(k)                                                     # (the sample published)
        sup.check(k, [0.5, 0.0])
    assert not sup.latched and sup.last_applied[0] == pytest.approx(0.5)


def test_a_reset_right_after_the_slew_limit_latched_does_not_latch_it_again(schema, tmp_path):
    """Reset in the sample after the latch: the released output goes back to safe through the
    limit (the way down, after a limited step up): that is the gateway's, not a reversal."""
    sup, ds, u = chattered_to_a_slew_latch(schema, tmp_path)
    assert "slew_limit:u_x" in sup.latched and u[0] == pytest.approx(2.0)
    assert sup.reset(12)["cleared"] == ["slew_limit:u_x"]
    for k in range(12, 16):
        feed(ds, k)
        sup.check(k, [8.0, 0.0])                                  # (made before it was told: held safe)
    assert not sup.latched and sup.last_applied[0] == 0.0


def test_one_long_step_limited_all_the_way_never_latches_the_slew_limit(schema, tmp_path):
    sup, ds = supervised(schema, slew_rig(tmp_path, "max_V_per_s = 200\nlatch_after_reversals = 2"))
    for k in range(100):                                          # 0 -> 8 V at 0.2 V an update: 40 samples
        feed(ds, k)
        u = sup.check(k, [8.0, -8.0])
    assert u == pytest.approx([8.0, -8.0]) and not sup.latched


def test_the_slew_limit_steps_in_whole_dac_codes_and_refuses_less_than_one(schema, tmp_path):
    """With the DACs' volts a code: the step is the largest whole number of codes within the limit
    (so the quantised output steps no more), and a limit below one code an update is refused."""
    rig = load_rig(slew_rig(tmp_path, "max_V_per_s = 200"))
    ds = rig.drivers.build(schema)
    outs = tuple(ds.dacs)
    q = {n: 20.0 / 65536 for n in outs}
    sup = SafetySupervisor(rig.safety, outs, {n: 10.0 for n in outs}, {n: 0.0 for n in outs}, ds.inputs,
                           quantum_V=q)
    feed(ds, 0)
    u = sup.check(0, [3.0, -3.0])
    assert u[0] == pytest.approx(655 * q["u_x"]) and u[0] <= 0.2 and u[1] == pytest.approx(-u[0])
    slow = load_rig(slew_rig(tmp_path, "max_V_per_s = 0.1"))
    with pytest.raises(ConfigError, match=r"less than one code of u_x an update .*allowed from 0.3052 V/s"):
        SafetySupervisor(slow.safety, outs, {n: 10.0 for n in outs}, {n: 0.0 for n in outs}, ds.inputs, quantum_V=q)


@pytest.mark.parametrize("table, says", [("max_V_per_s = 0", "max_V_per_s"), ('max_V_per_s = 1000\noutputs = [1.0]', "outputs"),
                                         ('max_V_per_s = 1000\noutputs = ["u_z"]', "'u_z' is not an output"),
                                         ("max_V_per_s = 1000\nlatch_after_reversals = -1", "latch_after_reversals")])
def test_a_bad_slew_limit_is_refused_at_load(tmp_path, table, says):
    with pytest.raises(ConfigError, match=says):
        load_rig(slew_rig(tmp_path, table))


def test_an_input_not_heard_yet_holds_what_it_feeds_without_a_fault_then_joins_bumplessly(cnc):
    """A gateway started before its devices: x and y did not answer the join. Their outputs are held
    safe (``waiting for x``), for as long as it takes, and nothing latches (stale_sensor is for an
    input that went silent). x's first frame releases u_x as a reset does: the controller is told
    ``resumed``, and its first command after that slews from 0 V; u_y waits on for y."""
    sup, ds = cnc
    assert sup.mark_absent("x") and sup.mark_absent("y") and not sup.mark_absent("forces")   # (forces feeds nothing)
    assert sup.waiting == {"x": (0,), "y": (1,)} and [e.kind for e in sup.events] == ["waiting", "waiting"]
    for k in range(500):                                         # ten times the stale limit
        sup.observe_inputs(k)
        assert sup.check(k, [2.0, -2.0] if k % 2 else [float("nan")] * 2) == [0.0, 0.0]   # (NaN: it saw none)
    assert sup.latched == {} and sup.held == {"u_x": "waiting for x", "u_y": "waiting for y"}
    assert not sup.take_resumed(500)
    e = ds.inputs["x"]
    e.position_mm, e.velocity_mm_s, e.last_k = 0.0, 0.0, 500
    sup.observe_inputs(500)
    assert sup.events[-1].kind == "joined" and "u_x released" in sup.events[-1].detail
    assert sup.held == {"u_x": "resuming", "u_y": "waiting for y"}  # (what the sample saying resumed shows)
    assert sup.check(500, [2.0, -2.0]) == [0.0, 0.0]              # made before the controller was told
    assert sup.held == {"u_x": "resuming", "u_y": "waiting for y"} and sup.take_resumed(501)
    got = []
    for k in range(501, 506):
        e.last_k = k
        sup.observe_inputs(k)
        got.append(sup.check(k, [1.2, -2.0]))
    assert got == [[0.5, 0.0], [1.0, 0.0], [1.2, 0.0], [1.2, 0.0], [1.2, 0.0]]
    assert sup.latched == {} and sup.held == {"u_y": "waiting for y"} and sup.status()["waiting_for"] == ["y"]


def test_an_input_that_joined_and_then_went_silent_is_a_stale_sensor(cnc):
    """Waiting is only for an input never heard: once x has answered, its silence latches as always."""
    sup, ds = cnc
    sup.mark_absent("x")
    feed(ds, 10)
    sup.observe_inputs(10)
    assert sup.waiting == {}
    limit = ds.inputs["x"].stale_after_samples
    for k in range(11, 12 + limit):
        ds.inputs["y"].last_k = k
        sup.observe_inputs(k)
        sup.check(k, [0.0, 0.0])
    assert "stale_sensor:x" in sup.latched


def test_an_input_its_answering_node_does_not_send_is_a_stale_sensor_not_waiting(schema):
    """x and y come from one node. Where the node answered the join with x but not y, y is not
    waited for (a channel the device does not send is a sensor fault); where the node joins later
    with x alone, y is waited for only ``stale_after_samples`` more, then latches."""
    sup, ds = supervised(schema, "cnc-virtual")
    assert not sup.mark_absent("y", 0, node_heard=True) and sup.waiting == {}
    feed(ds, 0)
    ds.inputs["y"].last_k = None
    sup.observe_inputs(0)
    sup.check(0, [0.0, 0.0])
    assert "stale_sensor:y" in sup.latched

    sup, ds = supervised(schema, "cnc-virtual")
    sup._input_nodes = {"x": ("CNC_ENC",), "y": ("CNC_ENC",)}     # (what watch_nodes sets from the rig)
    sup.mark_absent("x"), sup.mark_absent("y")
    limit = ds.inputs["y"].stale_after_samples
    x = ds.inputs["x"]
    for k in range(100, 100 + limit + 2):
        x.position_mm, x.velocity_mm_s, x.last_k = 0.0, 0.0, k     # x joins at 100; y never comes
        sup.observe_inputs(k)
        sup.check(k, [0.0, 0.0])
        assert sup.latched == {} or k >= 100 + limit, (k, sup.latched)
    assert "stale_sensor:y" in sup.latched and sup.waiting == {}


@pytest.mark.parametrize("gapped", [False, True])
def test_an_output_released_while_another_slews_gets_its_whole_slew(cnc, gapped):
    """Staggered releases (x's node joins, y's 30 samples later): u_x slews towards a command that
    swings faster than the slew and never meets it; u_y, released later, still ramps 0.5 V an
    update all the way to its 9.5 V (a window shared by all outputs ended u_y's slew early: a
    5 -> 9.5 V step; so did a gap slew begun while u_y was still held)."""
    sup, ds = cnc
    sup.mark_absent("x"), sup.mark_absent("y")
    x, y = ds.inputs["x"], ds.inputs["y"]
    applied = []
    for k in range(100, 200):
        x.position_mm, x.velocity_mm_s, x.last_k = 0.0, 0.0, k
        if k >= 130:
            y.position_mm, y.velocity_mm_s, y.last_k = 0.0, 0.0, k
        sup.observe_inputs(k)
        sup.take_resumed(k)
        gap = gapped and 101 <= k <= 103                # (a controller 3 ms late: a gap slew of every output)
        applied.append(sup.check(k, None if gap else [8.0 if k % 2 else -8.0, 9.5]))
    uy = np.array(applied)[:, 1]
    assert np.abs(np.diff(uy)).max() <= 0.5 + 1e-9 and uy[-1] == 9.5, uy
