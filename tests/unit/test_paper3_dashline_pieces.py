"""Paper III's dash-line controllers, piece by piece (no gateway): refusals at start, the rig
check, the HGTC's linear design; the loop itself is tests/hil/test_paper3_dashline.py."""
import pytest

from controllers.base import ControllerError, parse_settings
from controllers.dashline import Hgtc, Hmpc
from controllers.empc import EmpcArtifactError
from hillink.protocol import OutputInfo, RigInfo, SignalInfo

FEF = RigInfo("fef-test", "fef", 1e-3, "lockstep",
              tuple(SignalInfo(n, u) for n, u in (("ram_mm", "mm"), ("force_N", "N"), ("pmac_feed_mm_s", "mm/s"),
                                                  ("pmac_ram_ref_mm_s", "mm/s"), ("pmac_extrude", "0/1"),
                                                  ("pmac_program_state", "")))
              , (OutputInfo("u_ram", "V", -10, 10, 0),))


def test_a_missing_artifact_is_refused_at_start_with_the_command_that_builds_it(tmp_path, monkeypatch):
    monkeypatch.setenv("HIL_CACHE", str(tmp_path))
    with pytest.raises(EmpcArtifactError) as e:
        Hmpc(parse_settings(Hmpc.Settings, ["empc_points_per_axis=2", "slope_um_s_per_N=0.05"]))
    msg = str(e.value)
    assert "hil build empc" in msg and "--points-per-axis 2" in msg and "slope_um_s_per_N=0.05" in msg, msg


def test_settings_are_checked_before_anything_connects():
    with pytest.raises(ControllerError, match="dF_inner_N"):
        parse_settings(Hmpc.Settings, ["dF_inner_N=60"])
    with pytest.raises(ControllerError, match="stop_force_N"):
        parse_settings(Hgtc.Settings, ["stop_force_N=200", "extrusion_force_N=190"])
    with pytest.raises(ControllerError, match="network"):
        parse_settings(Hmpc.Settings, ["network=\"huge\""])


def test_a_rig_without_the_pmac_io_is_refused():
    c = Hgtc()
    cnc = RigInfo("cnc-test", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"), SignalInfo("y_mm", "mm")),
                  (OutputInfo("u_x", "V", -10, 10, 0), OutputInfo("u_y", "V", -10, 10, 0)))
    with pytest.raises(ControllerError, match="extrude bit"):
        c.reset(cnc)
    c.reset(FEF)                               # the FEF's signals: accepted


def test_hgtc_is_a_linear_design_at_its_design_force():
    """K_F = p_F / G0(190 N): on a paste whose G at its force is 12x that, the loop is 12x faster."""
    c = Hgtc(parse_settings(Hgtc.Settings, ["pole_force_1_s=60"]))
    G190 = c.model.G_N_per_mm(190.0)
    assert c.K_F == pytest.approx(60.0 / G190)
    assert 700 < G190 < 900                    # N/mm: Gypsum's l0 = 1 mm, 29.5 mm plunger (docs/paper3-offline.md)
    c.reset(FEF)
    from hillink.protocol import Sample
    idx = {s.name: i for i, s in enumerate(FEF.signals)}
    # extruding, 50 N below the reference, at rest: force control asks V_a0(F_ref) + K_F 50 N
    s = Sample(0, 0.0, [0.0, 140.0, 16.9, 0.01, 1.0, 2.0], idx)
    u = c.step(s)[0]
    V_d = c.model.V_a_mm_s(190.0) + c.K_F * 50.0
    assert u == pytest.approx(min(10.0, c.model.tau_r_s * c.settings.pole_velocity_1_s * V_d / c.model.K_r_mm_s_per_V))
    assert c.trace()[:3] == [190.0, 0.01, 1.0]
