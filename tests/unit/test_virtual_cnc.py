import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from virtual_hw.axis import FeedDriveAxis, FrictionParams
from virtual_hw.cnc import PAPER1_AXES
from virtual_hw.config import load_virtual_rig
from virtual_hw.milling import MillingParams, MillingProcess

T = 1e-3
RES = 1.075e-4


def cnc(*overrides):
    return load_virtual_rig("cnc-virtual", list(overrides)).build()


def test_frictionless_cnc_matches_a_continuous_time_integration():
    """2 s of random zero-order-held voltages: virtual CNC vs solve_ivp of the same ODE."""
    plant = cnc("devices.cnc.friction.enabled=false")
    rng = np.random.default_rng(42)
    u = rng.uniform(-10, 10, size=(2000, 2))
    ref = {"x": [0.0, 0.0], "y": [0.0, 0.0]}
    worst = 0.0
    for k in range(2000):
        plant.apply_command("CNC_DAC", (float(u[k, 0]), float(u[k, 1])))
        plant.step()
        for i, (ax, tau, K) in enumerate((("x", PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"]),
                                          ("y", PAPER1_AXES["tau_y_s"], PAPER1_AXES["K_y"]))):
            uk = u[k, i]
            sol = solve_ivp(lambda t, s: [s[1], (K * uk - s[1]) / tau], (0.0, T), ref[ax],
                            method="DOP853", rtol=1e-12, atol=1e-15)
            ref[ax] = list(sol.y[:, -1])
        worst = max(worst, abs(plant.x.x_mm - ref["x"][0]), abs(plant.y.x_mm - ref["y"][0]))
    assert worst < 1e-6, worst
    # and the encoder reports that position quantised at 0.1075 um
    cx, cy = plant.counts()
    assert cx == math.floor(plant.x.x_mm / RES) and cy == math.floor(plant.y.x_mm / RES)


@pytest.mark.parametrize("sign", [+1, -1])
def test_axis_sticks_then_breaks_away_at_the_static_level(sign):
    fr = FrictionParams()
    ax = FeedDriveAxis(PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"], T, fr, substeps=2)
    ramp_V_per_s = 0.1
    broke = None
    for k in range(3000):
        u = sign * ramp_V_per_s * k * T
        ax.step(u)
        if broke is None and ax.x_mm != 0.0:
            broke = abs(u)
    u_static = fr.static_mm_s / PAPER1_AXES["K_x"]
    assert broke is not None
    assert abs(broke - u_static) <= ramp_V_per_s * T + 1e-12     # within one ramp step of Fs/K
    assert ax.breakaways == 1                                     # broke away once, no chatter
    assert math.copysign(1, ax.v_mm_s) == sign


def test_axis_comes_to_rest_and_stays_without_chatter():
    fr = FrictionParams()
    ax = FeedDriveAxis(PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"], T, fr, substeps=2)
    for _ in range(200):
        ax.step(2.0)
    moving = ax.v_mm_s
    assert moving > 3.0
    hold = 0.9 * fr.static_mm_s / PAPER1_AXES["K_x"]               # below break-away, above Coulomb
    vs, xs = [], []
    for _ in range(500):
        ax.step(hold)
        vs.append(ax.v_mm_s)
        xs.append(ax.x_mm)
    assert ax.stuck and vs[-1] == 0.0
    first_zero = vs.index(0.0)
    assert all(v == 0.0 for v in vs[first_zero:])                 # exactly at rest from then on
    assert len(set(xs[first_zero:])) == 1
    assert all(v >= 0.0 for v in vs)                              # never reversed while stopping


def test_friction_slows_a_slow_move_by_the_coulomb_level():
    fr = FrictionParams(stribeck_mm_s=1e-3, viscous=0.0)
    ax = FeedDriveAxis(PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"], T, fr, substeps=2)
    u = 1.0
    for _ in range(500):
        ax.step(u)
    assert ax.v_mm_s == pytest.approx(PAPER1_AXES["K_x"] * u - fr.coulomb_mm_s, rel=1e-6)


def test_reversal_under_a_sine_voltage_is_clean():
    ax = FeedDriveAxis(PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"], T, FrictionParams(), substeps=2)
    xs = []
    for k in range(4000):
        ax.step(1.0 * math.sin(2 * math.pi * k * T))
        xs.append(ax.x_mm)
        assert math.isfinite(ax.x_mm) and abs(ax.v_mm_s) < 2.0
    assert ax.breakaways == 8                                     # once per half cycle (4 s at 1 Hz)
    assert max(xs) > 0.2


def test_encoder_noise_is_seeded_and_off_by_default():
    a = cnc()
    assert a.p.encoder_noise_counts == 0.0
    noisy = [cnc("devices.cnc.encoder_noise_counts=2.0") for _ in range(2)]
    for p in noisy:
        p.apply_command("CNC_DAC", (1.0, -1.0))
    seqs = [[(p.step(), p.counts())[1] for _ in range(50)] for p in noisy]
    assert seqs[0] == seqs[1]
    other = cnc("devices.cnc.encoder_noise_counts=2.0", "devices.cnc.seed=9")
    other.apply_command("CNC_DAC", (1.0, -1.0))
    assert [(other.step(), other.counts())[1] for _ in range(50)] != seqs[0]


def test_dac_saturates_at_10_V():
    p = cnc()
    p.apply_command("CNC_DAC", (15.0, -12.0))
    assert p.u == [10.0, -10.0]


def test_encoder_counter_wraps_at_32_bits():
    p = cnc(f"devices.cnc.encoder_offset_counts={2**31 - 1000}")
    p.apply_command("CNC_DAC", (5.0, 0.0))
    c0 = p.counts()[0]
    assert c0 == 2**31 - 1000
    for _ in range(100):
        p.step()
    assert p.counts()[0] < 0                     # wrapped to negative, as the hardware counter


# ------------------------------------------------------------------------- milling
def mill(**kw):
    return MillingProcess(MillingParams(enabled=True, **kw))


def test_no_motion_no_chip_no_force():
    assert mill().forces(0.01, 0.0, 0.0) == (0.0, 0.0, 0.0)


def test_force_grows_with_chip_load_as_the_model_says():
    m = mill()
    f2, f4 = m.max_normal_force_per_rev(2.0), m.max_normal_force_per_rev(4.0)
    # the cutting force dominates: F ~ f^(alpha_C + 1) = f^1.959
    assert f4 / f2 == pytest.approx(2 ** 1.959, rel=0.05)
    assert 20.0 < m.max_normal_force_per_rev(3.0) < 40.0          # ~30 N (Paper II's reference) near 3 mm/s


def test_forces_turn_with_the_direction_of_travel():
    m = mill()
    t = 0.0123
    fx, fy, fz = m.forces(t, 3.0, 0.0)
    psi = math.radians(35.0)
    # travelling at psi with the spindle turned on by psi gives the same forces rotated by psi
    t_rot = t + psi / m._omega
    gx, gy, gz = m.forces(t_rot, 3.0 * math.cos(psi), 3.0 * math.sin(psi))
    assert gx == pytest.approx(math.cos(psi) * fx - math.sin(psi) * fy, abs=1e-9)
    assert gy == pytest.approx(math.sin(psi) * fx + math.cos(psi) * fy, abs=1e-9)
    assert gz == pytest.approx(fz)


def test_force_does_not_depend_on_the_number_of_axial_divisions():
    a, b = mill(axial_divisions=10), mill(axial_divisions=80)
    assert a.max_normal_force_per_rev(3.0) == pytest.approx(b.max_normal_force_per_rev(3.0), rel=0.03)


def test_dynamometer_node_reports_forces_when_milling():
    p = cnc("devices.milling.enabled=true", "devices.milling.noise_N=0.0")
    assert p.node_names == ("CNC_ENC", "CNC_DYN")
    p.apply_command("CNC_DAC", (1.6, 0.0))       # ~3 mm/s along x
    for _ in range(100):
        p.step()
    frames = dict(p.measurements())
    from drivers.schema import load_schema
    fx, fy, fz = load_schema().message("DYNAMOMETER").decode(frames[0x182])
    assert 5.0 < math.hypot(fx, fy) < 60.0
    assert (fx, fy, fz) == pytest.approx(p.forces_N, abs=0.006)


def test_chip_is_the_advance_over_one_tooth_period():
    """The feed per tooth is the tool's advance since the previous flute (not its instantaneous
    speed): a +-1 V alternation at the Nyquist rate (the error-space law's chatter) about the
    volts of a steady 3 mm/s feed leaves the per-revolution force within 2 % of the steady one,
    where an instantaneous-speed chip would swing it by ~10 %."""
    def run(alternate: float) -> tuple[float, float]:
        p = cnc("devices.milling.enabled=true", "devices.milling.noise_N=0.0", "devices.cnc.friction.enabled=false")
        F, v = [], []
        for k in range(400):
            p.apply_command("CNC_DAC", (3.0 / 1.882 + (alternate if k % 2 else -alternate), 0.0))
            p.step()
            p.measurements()
            if k >= 200:
                F.append(math.hypot(*p.forces_N[:2]))
                v.append(abs(p.x.v_mm_s))
        return max(F), (max(v) - min(v)) / 3.0
    steady, _ = run(0.0)
    chatter, swing = run(1.0)
    assert swing > 0.05                              # the speed does swing ~+-5 % at 500 Hz
    assert chatter == pytest.approx(steady, rel=0.02)
    p = cnc("devices.milling.enabled=true")
    assert p.tooth_advance_mm() == (0.0, 0.0)        # at rest: no chip


# ---- the spindle drive and the Z stage (CNC_SPINDLE, milling rigs) -----------------------------------
def milling_rig(*overrides):
    return load_virtual_rig("cnc-milling-virtual", ["devices.milling.noise_N=0.0", *overrides]).build()


def feed_x(p, volts: float, samples: int, u_spindle: float, u_z: float) -> list[float]:
    """Drive x at ``volts`` with the spindle and Z commanded; the lateral force of each sample, N."""
    out = []
    for _ in range(samples):
        p.apply_command("CNC_DAC", (volts, 0.0))
        p.apply_command("CNC_SPINDLE", (u_z, u_spindle))      # (the DBC's order: u_z, u_spindle)
        p.step()
        p.measurements()
        out.append(math.hypot(*p.forces_N[:2]))
    return out


def test_the_milling_rig_takes_the_spindle_and_z_from_the_wire():
    p = milling_rig()
    assert p.command_messages == ("CNC_DAC", "CNC_SPINDLE")
    assert (p.head.rpm, p.head.z_mm) == (7000.0, -0.5)        # start = "in_cut": Paper II's runs begin in the slot
    # Z: first order at 5 ms, at most 20 mm/s, standing on its 1 um target; the spindle ramps at 50 000 rpm/s
    feed_x(p, 0.0, 1, 8000.0 / 1023.0, 5.0 / 0.8191)
    assert p.head.rpm_cmd == 8000.0 and p.head.z_cmd == 5.0
    assert p.head.rpm == 7050.0 and p.head.z_mm == pytest.approx(-0.5 + 0.02)   # speed-limited, not a jump
    feed_x(p, 0.0, 400, 8000.0 / 1023.0, 5.0 / 0.8191)
    assert p.head.rpm == 8000.0 and p.head.z_mm == 5.0
    p.apply_command("CNC_SPINDLE", (0.0, -3.0))                # a negative speed input reads as 0 V
    assert p.head.rpm_cmd == 0.0


def test_no_force_with_the_tool_above_the_stock_and_the_cut_follows_the_depth():
    p = milling_rig()
    s = 7000.0 / 1023.0
    deep = feed_x(p, 1.6, 300, s, -0.5 / 0.8191)[-50:]        # ~3 mm/s in the slot, 0.5 mm deep
    assert 20.0 < max(deep) < 60.0
    lifted = feed_x(p, 1.6, 300, s, 1.0 / 0.8191)[-50:]       # the tool 1 mm above the stock
    assert max(lifted) == 0.0
    shallow = feed_x(p, 1.6, 300, s, -0.3 / 0.8191)[-50:]     # back in, 0.3 mm deep
    assert 0.3 * max(deep) < max(shallow) < 0.9 * max(deep)


def test_a_tool_moving_in_the_stock_without_cutting_speed_reads_full_scale():
    p = milling_rig()
    f = feed_x(p, 1.6, 300, 0.0, -0.5 / 0.8191)               # the spindle stops, the table keeps feeding
    # ramping down the chip thickens (past the dynamometer's 250 N), then below 1000 rpm: full scale
    assert max(f[:130]) > 250.0 and f[-1] == pytest.approx(250.0) and p.crash_samples > 100
    still = milling_rig()
    assert max(feed_x(still, 0.0, 300, 0.0, -0.5 / 0.8191)) == 0.0   # standing still: nothing
    assert still.crash_samples == 0


def test_start_up_lifts_the_tool_to_the_z_outputs_safe_position():
    p = milling_rig('devices.milling.start="up"')
    assert (p.head.rpm, p.head.z_mm) == (0.0, 5.0)            # safe_V 6.1043 V x 0.8191 mm/V, on the 1 um step
    from drivers.errors import ConfigError
    with pytest.raises(ConfigError, match="'up' needs the CNC_SPINDLE outputs"):
        load_virtual_rig("cnc-virtual", ["devices.milling.enabled=true", 'devices.milling.start="up"'])
