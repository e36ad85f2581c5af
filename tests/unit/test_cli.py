import json
import subprocess
import sys

import pytest


def hil(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "hiltools", *args], capture_output=True, text=True, timeout=timeout)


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
    assert {m["name"] for m in d["messages"]} >= {"SYNC", "CNC_DAC", "PMAC_FEED", "NODE_STATUS_CNC_ENC", "NODE_STATUS_PMAC_IO"}
    assert all(v["within_half"] for v in d["bus_load"].values())


def test_bench_recorder_prints_both_writers_figures_and_every_row_recorded():
    """The figures are the benchmark's (README); the test checks what it reports, not a timing."""
    r = hil("bench", "recorder", "--json", "--trials", "1", "--seconds", "0.5")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert set(res["total"]) == {"thread", "process"} and res["ok"] is True
    for w in ("thread", "process"):
        t = res["trials"][w][0]
        assert t["rows"] == t["served"] > 100 and t["gaps_over_5ms"] <= t["gaps_over_2ms"]
    assert "gaps_over_5ms_thread_per_process" in res
    assert hil("bench", "recorder", "--trials", "0").returncode == 2


def test_bench_plant_prints_json():
    r = hil("bench", "plant", "--json", "--steps", "2000", timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["us_per_step_cnc"] > 0 and res["us_per_step_fef"] > 0 and res["us_per_step_cnc_milling"] > 0


@pytest.mark.parametrize("override,key", [
    ("devices.cnc.tau_x_s=0", "devices.cnc.tau_x_s"),
    ("devices.cnc.friction.static_mm_s=0.01", "devices.cnc.friction.static_mm_s"),
    ("devices.milling.flutes=40", "devices.milling.flutes"),
    ("devices.cnc.frictoin=1", "devices.cnc.frictoin"),
])
def test_virtual_refuses_bad_device_settings(override, key):
    r = hil("virtual", "cnc", "--rig", "cnc-virtual", "--set", override, "--duration", "0.1")
    assert r.returncode == 2 and key in r.stderr, r.stderr


def test_virtual_refuses_a_rig_of_the_other_machine():
    r = hil("virtual", "cnc", "--rig", "fef-virtual", "--duration", "0.1")
    assert r.returncode == 2 and "fef rig" in r.stderr


def test_virtual_fef_paste_must_be_a_preset():
    r = hil("rigs", "show", "fef-virtual", "--set", "devices.fef.paste=clay")
    assert r.returncode == 2 and "devices.fef.paste" in r.stderr and "gypsum-run" in r.stderr


def test_rigs_show_includes_the_resolved_devices():
    d = json.loads(hil("rigs", "show", "fef-virtual", "--json", "--set", "devices.fef.paste=alumina45").stdout)
    assert d["devices_resolved"]["fef"]["paste"] == "alumina45"
    assert d["devices_resolved"]["scales"]["lc_gain_N_per_count"] == 7.0


def test_pastes_table():
    rows = json.loads(hil("virtual", "pastes", "--json").stdout)
    by = {r["paste"]: r for r in rows}
    assert by["gypsum-run"]["steady_force_N"] == pytest.approx(190.0, abs=0.5)
    assert by["alumina60-run"]["steady_force_N"] == pytest.approx(585.0, abs=0.5)
    assert by["gypsum12"]["steady_force_N"] == pytest.approx(250.5, abs=0.5)   # Table 1 vs the 190 N measured
    assert all(r["startup_full_ram_s"] < 0.5 for r in rows)                    # within HGTC's 0.5 s switch


def test_the_pid_sine_starts_where_the_axis_is_whatever_the_gateways_clock():
    """Connected to a gateway that has run for 123.4 s, the PID's sine starts at its zero crossing
    at the axis' position (it used the gateway's clock: a ~0.155 mm jump, an 8 V kick)."""
    from controllers.simple import Pid, PidSettings
    from hillink.protocol import Sample
    from tests.unit.inprocess import RIG
    pid = Pid(PidSettings(amplitude_mm=0.2, frequency_hz=1.0))
    pid.reset(RIG)
    index = {n: i for i, n in enumerate(RIG.signal_names)}
    u0 = pid.step(Sample(123_400, 123.4, [1.0, -2.0], index))
    u1 = pid.step(Sample(123_401, 123.401, [1.0, -2.0], index))
    assert all(abs(v) < 1e-9 for v in u0), u0                     # no kick at connect
    assert 0.0 < u1[0] < 0.01 and 0.0 < u1[1] < 0.01, u1          # the sine rises from there, from rest



def test_the_pid_uses_the_samples_time_and_resumes_from_the_applied_output():
    """A skipped slot is a longer step for the PID's derivative, not a kick (it divided by a fixed
    T: 2.63 -> -1.47 V after one skipped slot); after a reset its first command is the output the
    DAC holds (tracking), and it holds where the axes are."""
    from controllers.simple import Pid, PidSettings
    from hillink.protocol import Sample
    from tests.unit.inprocess import RIG
    index = {n: i for i, n in enumerate(RIG.signal_names)}

    def run(ks):
        pid = Pid(PidSettings(setpoints_mm={"x": 0.0, "y": 0.0}, ki=0.0))
        pid.reset(RIG)
        return [pid.step(Sample(k, k * 1e-3, [0.01 * k, 0.0], index))[0] for k in ks]   # x at 10 mm/s
    steady = run(range(10))
    skipped = run([0, 1, 2, 3, 7, 8])                   # three slots skipped before sample 7
    assert skipped[4] == pytest.approx(-60.0 * 0.07 - 0.5 * 10.0, abs=1e-9)   # kp e + kd de/dt, de/dt = -10 mm/s
    assert abs(skipped[4] - steady[7]) < 1e-9 and abs(skipped[5] - steady[8]) < 1e-9
    pid = Pid(PidSettings())
    pid.reset(RIG)
    for k in range(5):
        pid.step(Sample(k, k * 1e-3, [0.2, -0.1], index))
    back = Sample(900, 0.9, [0.35, -0.25], index, applied=[1.5, -0.5], resumed=True)
    pid.resume(back)
    assert pid.step(back) == pytest.approx([1.5, -0.5])        # bumpless: what the DAC holds
    assert pid.sp == [0.35, -0.25]                            # it holds where the axes are now


def test_the_pids_derivative_takes_a_late_answer_at_its_own_time():
    """A late answer repeats the position measured a sample before (age 1): the PID's error is
    taken against the set point of that time and its slope does not change, so tracking a sine at
    6.3 mm/s a late answer is no kick (it read a stopped axis: kd x 6.3 mm/s = 3.1 V, then the
    double step the other way; `hil bench resume` saw -3.6 -> -7.3 -> -4.1 -> +0.2 V)."""
    import math

    from controllers.simple import Pid, PidSettings
    from hillink.protocol import Sample
    from tests.unit.inprocess import RIG
    index = {n: i for i, n in enumerate(RIG.signal_names)}

    def run(late: set):
        pid = Pid(PidSettings(setpoints_mm={"x": 0.0, "y": 0.0}, ki=0.0, soft_start_s=0.0))
        pid.reset(RIG)
        out, x = [], 0.0
        for k in range(40):
            if k not in late:                             # the axis lags the sine by 5 um
                x = 0.5 * math.sin(2 * math.pi * 2.0 * k * 1e-3) - 0.005
            age = [1, 1] if k in late else [0, 0]
            out.append(pid.step(Sample(k, k * 1e-3, [x, 0.0], index, ages=age))[0])
        return out
    fresh, late = run(set()), run({26})
    steps = [abs(b - a) for a, b in zip(late[20:], late[21:])]      # (the slope's window filled)
    normal = max(abs(b - a) for a, b in zip(fresh[20:], fresh[21:]))  # kp v T = 0.38 V
    assert normal < 0.4 and max(steps) < 2 * normal + 1e-6, steps   # held a sample, then caught up
    assert abs(late[26] - late[25]) < 0.1 and abs(late[27] - fresh[27]) < 0.01


def test_the_pids_sine_starts_at_rest_at_connect_and_after_a_reset():
    """The PID's sine starts from rest (its amplitude rising over soft_start_s): its first command
    at connect is 0 V, where the sine's velocity step was a kd A w = 3.1 V kick (0.5 mm, 2 Hz);
    after a reset it starts from the applied output and steps no more than tracking does."""
    import math

    from controllers.simple import Pid, PidSettings
    from hillink.protocol import Sample
    from tests.unit.inprocess import RIG
    index = {n: i for i, n in enumerate(RIG.signal_names)}
    for soft in (0.25, 0.0):
        pid = Pid(PidSettings(amplitude_mm=0.5, frequency_hz=2.0, soft_start_s=soft))
        pid.reset(RIG)
        first = pid.step(Sample(5, 0.005, [0.3, -0.2], index))[0]
        assert first == pytest.approx(0.0 if soft else 0.5 * 0.5 * 2 * math.pi * 2.0), (soft, first)
        back = Sample(900, 0.9, [0.3, -0.2], index, applied=[1.0, 0.0], resumed=True)
        pid.resume(back)
        u = [pid.step(back)[0]]
        for k in range(901, 1000):       # the axis does not move yet (the gateway ramps the output)
            u.append(pid.step(Sample(k, k * 1e-3, [0.3, -0.2], index, applied=[1.0, 0.0]))[0])
        steps = [abs(b - a) for a, b in zip(u, u[1:])]
        assert u[0] == pytest.approx(1.0) and max(steps) < 0.6, (soft, max(steps))  # (kp v T = 0.38 V)


def test_the_pid_resumed_on_a_moving_axis_does_not_kick_when_its_slope_comes():
    """Reset while the axis still moves (1.3 mm/s): the PID's first command is the applied output,
    and the D term's slope, 0 until a second position came, would then step it by -kd v = 0.65 V
    (`hil bench resume` under load: 0.668 V). Its integrator takes that kd v instead: the steps of
    the first samples are what the moving axis makes through kp (60 V/mm x 1.3 um = 0.08 V)."""
    from controllers.simple import Pid, PidSettings
    from hillink.protocol import Sample
    from tests.unit.inprocess import RIG
    index = {n: i for i, n in enumerate(RIG.signal_names)}
    pid = Pid(PidSettings())
    pid.reset(RIG)
    for k in range(5):
        pid.step(Sample(k, k * 1e-3, [0.2, -0.1], index))
    pid.resume(Sample(900, 0.9, [0.3, -0.1], index, applied=[1.0, 0.0], resumed=True))
    u = [pid.step(Sample(k, k * 1e-3, [0.3 + 1.3e-3 * (k - 900), -0.1], index, applied=[1.0, 0.0]))[0]
         for k in range(900, 910)]
    steps = [abs(b - a) for a, b in zip(u, u[1:])]
    assert u[0] == pytest.approx(1.0) and max(steps) < 0.1, steps


def test_the_pid_acts_on_no_position_that_never_came():
    """An input that never answered is NaN with no age: the PID commands 0 V for its axis (the
    applied output after a reset) and keeps NaN out of its history, so the first real position
    gives a finite command, not W samples of NaN."""
    import math

    from controllers.simple import Pid, PidSettings
    from hillink.protocol import Sample
    from tests.unit.inprocess import RIG
    index = {n: i for i, n in enumerate(RIG.signal_names)}
    pid = Pid(PidSettings(setpoints_mm={"x": 0.0, "y": 0.0}))
    pid.reset(RIG)
    u0 = pid.step(Sample(0, 0.0, [math.nan, 0.1], index, ages=[None, 0]))
    assert u0[0] == 0.0 and math.isfinite(u0[1])
    u1 = pid.step(Sample(1, 1e-3, [0.05, 0.1], index, ages=[0, 0]))
    u2 = pid.step(Sample(2, 2e-3, [0.05, 0.1], index, ages=[0, 0]))
    assert all(math.isfinite(v) for v in u1 + u2), (u1, u2)
    hold = Pid(PidSettings())                    # no set points: "where it is", once a position came
    hold.reset(RIG)
    assert hold.step(Sample(0, 0.0, [math.nan, 0.1], index, ages=[None, 0]))[0] == 0.0
    u = [hold.step(Sample(k, k * 1e-3, [0.05, 0.1], index, ages=[0, 0]))[0] for k in (1, 2, 3)]
    assert u == pytest.approx([0.0, 0.0, 0.0]), u             # (a NaN set point was clamped to +10 V)


def test_the_runner_resumes_once_per_run_of_resumed_samples():
    """The gateway says ``resumed`` on every sample until the controller's command releases the
    outputs; the runner calls ``resume`` on the first of a run only (a resume slower than a period,
    repeated on each, would never command), and every sample is still answered."""
    from controllers.runner import _answer
    from hillink.protocol import Sample

    class Ctl:
        resumes, steps = 0, 0

        def resume(self, s):
            self.resumes += 1

        def step(self, s):
            self.steps += 1
            return [0.0]

    class Link:
        sent = []

        def send_command(self, k, u, trace):
            self.sent.append(k)

    ctl, link, was = Ctl(), Link(), False
    for k, said in enumerate([False, True, True, True, False, True]):
        _, was = _answer(ctl, link, Sample(k, k * 1e-3, [0.0], {"x_mm": 0}, resumed=said), None, was)
    assert ctl.resumes == 2 and ctl.steps == 6 and link.sent == [0, 1, 2, 3, 4, 5]
