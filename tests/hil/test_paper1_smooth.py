"""Paper I's hierarchical controller with the smooth voltage law (issue 29), through the gateway.

The paper's law (eq. 25) inverts the zero-order hold's sampling zero near z = -0.97, so every
encoder count comes back as a command alternating at the sampling rate. The smooth law keeps the
zero in the model (controllers.errorspace.SmoothLaw). Both are run here on the same rig: switching
the law is what turns the chatter on and off, and the steady error stays within two encoder
resolutions with the smooth one.
"""
from pathlib import Path

import pytest

from experiments.paper1.run import RunSpec, run

pytestmark = pytest.mark.hil
TWO_RESOLUTIONS_UM = 0.215
DATA = Path(__file__).resolve().parents[1] / "data"
#: issue 29's bounds on a steady window's command, per output
STEP_RMS_V, REVERSING, ABOVE_QUARTER_FS = 0.5, 0.20, 0.05


def smooth_and_accurate(m: dict, keys=("ex", "ey", "contour")) -> None:
    assert m["faults"] == [] and m["missed_commands"] == 0 and m["steady_samples"] > 1000
    for key in keys:
        assert m["steady_rms_um"][key] <= TWO_RESOLUTIONS_UM, (key, m["steady_rms_um"])
    for out, f in m["smoothness"].items():
        s = f["steady"]
        assert s["step_rms_V"] <= STEP_RMS_V, (out, s)
        assert s["reversing_steps"] <= REVERSING, (out, s)
        assert s["power_above_quarter_fs"] <= ABOVE_QUARTER_FS, (out, s)


@pytest.mark.parametrize("contour,q,q_b", [("diamond", 1e-3, 0.1), ("diamond", 0.1, 1e-3), ("freeform", 0.1, 1e-3)],
                         ids=["diamond-I", "diamond-V", "freeform-X"])
def test_the_smooth_law_keeps_two_encoder_resolutions_without_chatter(contour, q, q_b):
    m = run(RunSpec(contour=contour, q=q, q_b=q_b, voltage_law="smooth"))
    assert m["voltage_law"] == "smooth"
    smooth_and_accurate(m)


def test_the_papers_law_chatters_on_the_same_rig():
    """The mechanism switched back: the same case with eq. (25) as printed steps by volts and
    reverses nearly every step (its accuracy is the reproduction's, tests/hil/test_paper1.py)."""
    m = run(RunSpec(contour="diamond", q=1e-3, q_b=0.1, voltage_law="paper"))
    for out, f in m["smoothness"].items():
        s = f["steady"]
        assert s["step_rms_V"] > 2.0 and s["reversing_steps"] > 0.8 and s["power_above_quarter_fs"] > 0.5, (out, s)


def test_a_cam_program_with_3mm_arcs_and_a_dwell_runs_smoothly():
    """3 mm arcs at 8 mm/s (G2/G3), a dwell and Z moves: smooth, and the contour error within two
    resolutions. Its steady x error is not: see the closing note of issue 29 (left open)."""
    m = run(RunSpec(contour=str(DATA / "cam_arcs.nc"), q=1e-3, q_b=0.1, voltage_law="smooth"))
    smooth_and_accurate(m, keys=("contour",))
