import math

import pytest

from drivers.config import Section
from drivers.errors import ConfigError
from virtual_hw.axis import FrictionParams
from virtual_hw.config import load_virtual_rig
from virtual_hw.extruder import PASTES, Bead, BubbleParams, Extruder, ExtruderParams
from virtual_hw.pmac import DWELL, DONE, IDLE, RUNNING, DashProgram, VirtualPmac

T = 1e-3


def extruder(**kw):
    kw.setdefault("load_cell_noise_N", 0.0)
    kw.setdefault("friction", FrictionParams(enabled=False))
    return Extruder(ExtruderParams(**kw), T)


@pytest.mark.parametrize("paste", sorted(PASTES))
def test_force_settles_on_the_bulk_velocity_line(paste):
    """Ram held at 0.01 mm/s from rest: the force settles where V_a(F) = V_r, within 1 %."""
    e = extruder(paste=paste)
    V = 0.01
    u = V / e.p.K_r
    F_line = PASTES[paste].steady_force_N(V)
    hist = []
    for k in range(400_000):
        e.step(u)
        if k % 1000 == 0:
            hist.append(e.force_N)
        if k > 20_000 and k % 1000 == 0 and abs(hist[-1] - hist[-2]) < 1e-4 * F_line:
            break
    assert e.ram.v_mm_s == pytest.approx(V, rel=1e-9)
    assert e.force_N == pytest.approx(F_line, rel=0.01), (paste, e.force_N, F_line)
    assert PASTES[paste].bulk_velocity_mm_s(e.force_N) == pytest.approx(V, rel=0.02)


def test_force_dynamics_are_li_et_al_eq_2():
    """dF/dt = G(F) (V_r - V_a(F)) with G(F) = (F - F_fp + A_p p_atm)^2 / (A_p p_0 l_0)."""
    e = extruder(paste="gypsum-run")
    e.set_force(150.0)
    e.ram.reset(0.0, 1.0)
    for _ in range(20):                      # settle the ram at 1 mm/s
        e.step(1.0 / e.p.K_r)
    F0 = e.force_N
    e.step(1.0 / e.p.K_r)
    dFdt = (e.force_N - F0) / T
    Fm = 0.5 * (F0 + e.force_N)                  # the step's midpoint
    want = e.gain_G(Fm) * (1.0 - PASTES["gypsum-run"].bulk_velocity_mm_s(Fm))
    assert dFdt == pytest.approx(want, rel=1e-4)


def test_reference_scale_of_the_force_build_up():
    """REFERENCE.md: near 200 N, G ~ 8e5 N/m with a 29.5 mm plunger and l0 = 1 mm (its rough figure;
    (200 - 20 + 69.25)^2 / (683.5 * 0.101325 * 1) = 897 N/mm exactly), and a 10 um/s mismatch moves
    the force ~9 N/s."""
    e = extruder(paste="gypsum-run")
    assert e.gain_G(200.0) * 1e3 == pytest.approx(8e5, rel=0.15)
    assert e.gain_G(200.0) * 0.010 == pytest.approx(9.0, rel=0.1)


def test_bubble_release_drops_the_force_and_pauses_the_flow():
    e = extruder(paste="gypsum-run", bubbles=BubbleParams(times_s=(0.5,), sizes_N=(60.0,), release_s=0.05))
    e.set_force(200.0)
    u = 0.01 / e.p.K_r
    before = None
    flows = []
    for k in range(700):
        if abs(e.t_s + T - 0.5) < T / 2:
            before = e.force_N
        e.step(u)
        flows.append((e.t_s, e.flow_mm3_s, e.force_N))
    (t_rel, drop), = e.bubbles_released
    assert t_rel == pytest.approx(0.5, abs=T)
    assert drop == pytest.approx(60.0, abs=1e-9)
    after = next(F for t, q, F in flows if abs(t - 0.5) < T / 2)
    assert before - after == pytest.approx(60.0, abs=0.5)        # one period of flow on top
    paused = [q for t, q, F in flows if 0.5 + T < t < 0.55 - T]
    assert paused and all(q == 0.0 for q in paused)
    assert [q for t, q, F in flows if t > 0.56][0] > 0.0           # and then paste flows again


def test_random_bubbles_are_seeded():
    def run(seed):
        e = extruder(paste="gypsum-run", bubbles=BubbleParams(rate_per_s=5.0, seed=seed))
        e.set_force(200.0)
        for _ in range(3000):
            e.step(0.01 / e.p.K_r)
        return e.bubbles_released
    a, b, c = run(3), run(3), run(4)
    assert a == b and a != c and len(a) >= 2
    assert all(30.0 <= size <= 80.0 + 1e-9 for _, size in a)


def test_bubble_settings_are_checked():
    with pytest.raises(ConfigError, match="one size per time"):
        Section({"times_s": [1.0, 2.0], "sizes_N": [50.0]}, "devices.fef.bubbles").load(BubbleParams)


def test_nozzle_velocity_is_volume_conservation():
    e = extruder()
    # V_n = (r_p / r_n)^2 V_r: 0.01 mm/s through 29.5 -> 0.609 mm is 23.5 mm/s; 16.9 mm/s is 0.72 V_n
    Vn = e.area_ratio * 0.01
    assert Vn == pytest.approx(23.46, rel=1e-3)
    assert 16.9 / Vn == pytest.approx(0.72, abs=0.005)


def test_bead_width_from_flow_and_table_speed():
    b = Bead(0.609, 0.1)
    b.start_dash(0.0)
    Q, Vt = 7.0, 16.9            # mm^3/s, mm/s
    for k in range(2000):
        s = Vt * (k + 0.5) * T
        b.deposit(s, Q * T)
    w = b.summary()[0]["mean_width_mm"]
    assert w == pytest.approx(math.sqrt(4 * Q / (math.pi * Vt)), rel=0.01)


def test_pmac_runs_the_dash_program():
    prog = DashProgram(dashes=2, dash_length_mm=10.0, feed_mm_s=16.9, gap_mm=5.0, travel_mm_s=25.0,
                       ram_velocity_mm_s=0.01, dwell_s=0.07, start_delay_s=0.1, end_delay_s=0.1)
    pm = VirtualPmac(prog, T)
    for _ in range(5):                        # not started: it waits in IDLE
        pm.advance()
    assert pm.state == IDLE and pm.t_s == 0.0 and not pm.extrude
    pm.start()
    seen = []
    while not pm.done and pm.t_s < 10:
        seen.append((round(pm.t_s, 6), pm.state, pm.extrude, pm.feed_mm_s, pm.ram_ref_mm_s))
        pm.advance()
    states = [s[1] for s in seen]
    assert states[0] == IDLE and pm.state == DONE
    dwell = [s for s in seen if s[1] == DWELL]
    assert len(dwell) == 2 * 70 and all(s[2] and s[3] == 0.0 and s[4] == 0.01 for s in dwell)
    cutting = [s for s in seen if s[1] == RUNNING and s[2]]
    assert len(cutting) == pytest.approx(2 * 10.0 / 16.9 / T, abs=2) and all(s[3] == 16.9 for s in cutting)
    travel = [s for s in seen if s[1] == RUNNING and not s[2] and s[3] > 0]
    # the table travels on past the last dash too (a sensor behind the nozzle sees it whole)
    assert len(travel) == pytest.approx(2 * 5.0 / 25.0 / T, abs=2) and all(s[4] == 0.0 for s in travel)
    assert pm.s_mm == pytest.approx(30.0)
    assert prog.duration_s == pytest.approx(0.1 + 2 * 0.07 + 2 * 10 / 16.9 + 2 * 5 / 25 + 0.1)
    # started again after DONE: the program runs from its beginning, the path and dashes go on
    pm.start()
    assert pm.state == IDLE and pm.dash == 1 and pm.s_mm == pytest.approx(30.0)
    while not pm.extrude:
        pm.advance()
    assert pm.state == DWELL and pm.dash == 2 and pm.ram_ref_mm_s == 0.01
    while not pm.done:
        pm.advance()
    assert pm.s_mm == pytest.approx(60.0) and pm.dash == 3 and pm.runs == 2


def test_virtual_fef_frames_decode_through_the_rig_drivers(schema):
    cfg = load_virtual_rig("fef-virtual", ["devices.fef.load_cell_noise_N=0.0"])
    plant = cfg.build(schema)
    from gateway.config import load_rig
    from drivers.transport.base import Frame
    ds = load_rig("fef-virtual").drivers.build(schema)
    plant.extruder.set_force(190.0)
    plant.apply_command("PMAC_START", (1,))   # what the gateway sends when a run starts
    for k in range(700):                      # into the first dash's dwell
        plant.apply_command("RAM_DAC", (0.01 / 0.333,))
        plant.step()
        for fid, data in plant.measurements():
            ds.dispatcher.dispatch(Frame(fid, data), k)
    force, pmac, ram = ds.inputs["force"], ds.inputs["pmac"], ds.inputs["ram"]
    assert force.force_N == pytest.approx(plant.extruder.force_N, abs=3.5)     # the 7 N resolution
    assert force.force_N % 7.0 == pytest.approx(0.0, abs=1e-9)
    assert pmac.extrude and pmac.program_state_name in ("DWELL", "RUNNING")
    assert pmac.ram_ref_mm_s == pytest.approx(0.01, rel=0.02)
    assert ram.position_mm == pytest.approx(plant.extruder.ram.x_mm, abs=2.5e-5)
    assert ds.dispatcher.total_rejected == 0


def test_a_whole_dash_program_lays_lines(schema):
    """Open loop at the ram speed the program asks: the lines come out about one nozzle wide."""
    cfg = load_virtual_rig("fef-virtual", ["devices.fef.load_cell_noise_N=0.0", "devices.pmac.dwell_s=0.0",
                                           "devices.fef.friction.enabled=false"])
    plant = cfg.build(schema)
    plant.extruder.set_force(PASTES["gypsum-run"].steady_force_N(0.01))
    plant.apply_command("PMAC_START", (1,))
    plant.apply_command("PMAC_START", (1,))   # a repeated frame does not restart it
    widths = []
    while not plant.pmac.done:
        plant.apply_command("RAM_DAC", (plant.pmac.ram_ref_mm_s / 0.333,))
        plant.step()
        if plant.sensor.valid:
            widths.append((plant.sensor.dash, plant.sensor.s_mm, plant.sensor.width_mm))
        if len(widths) == 1:
            apply_at = plant.pmac.s_mm          # the sensor first sees the line 3 mm behind the nozzle
    assert apply_at == pytest.approx(3.0, abs=0.05)
    dashes = plant.bead.summary()
    assert len(dashes) == 3
    # the sensor saw every dash whole, and its widths are the bead's
    for d in dashes:
        seen = [w for k, s, w in widths if k == d["dash"] and 1.0 <= s <= d["length_mm"] - 1.0]
        assert seen and sum(seen) / len(seen) == pytest.approx(d["mean_width_mm"], rel=0.02), d
        assert max(s for k, s, _ in widths if k == d["dash"]) >= 19.8
    for d in dashes:
        # steady flow at V_r = 0.01 mm/s and 16.9 mm/s: w = d_n sqrt(V_n / V_t) = 1.18 d_n
        assert d["mean_width_over_nozzle"] == pytest.approx(math.sqrt(1 / 0.72), rel=0.1), d
