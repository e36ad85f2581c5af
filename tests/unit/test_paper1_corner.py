"""Why the true right-corner contour error of Paper I's case V is not below case I's.

The HIL suite (tests/hil/test_paper1.py) finds that the true distance to the diamond at the right
corner does not fall with q/q_b (I 16.8 um, V 18.9 um through the gateway), while Paper I's
estimate does. These tests pin the cause, in process (controller + the virtual CNC's exact axis
model, friction on, no gateway), so the explanation in docs/paper1.md and the closing note can be
checked:

1. The constant-velocity reference reverses v_x at the corner. Eq. (25)'s feedforward
   ``a(z) r / b1`` asks for that in one sample, then brakes: about -128 V, then about +112 V over
   the next two samples (the ``(z - p)`` factor of ``a(z)`` stops the acceleration it assumed). The first is
   clipped to -10 V; the brake is still asked for.
2. With a strong axial weight (case I, q_b = 0.1) the feedback overrides the brake and x stays at
   -10 V. With q_b = 1e-3 (case V) the axial gain is about half, the brake wins, and eq. (25)
   puts +10 V on x at the corner sample: x is pushed outward, past the apex.
3. The true error of case V is then its x overshoot past the 40 deg apex (the nearest point of
   the path is the apex), about twice case I's.
4. Counterfactual: hold x at -10 V for the two samples after the corner (what case I does anyway)
   and case V's true right-corner error is at most 0.7 x case I's: the contour weighting itself
   does what Paper I reports; the feedforward's brake under saturation undoes it.
"""
import numpy as np
import pytest

from controllers.contour import ContourSettings, HierarchicalContour
from hillink.protocol import Sample
from tests.unit.inprocess import INDEX, RIG, paper1_axes

CASE_I, CASE_IV, CASE_V = (1e-3, 0.1), (0.1, 1e-2), (0.1, 1e-3)
APEX_X_MM = 10.0                     # the right corner of the default 10 mm diamond


def closed_loop(q: float, q_b: float, hold_x_samples: int = 0) -> dict:
    """Run the diamond in process; optionally force u_x = -10 V for the first samples after the
    right corner. Returns positions (mm), applied volts, the true distance (mm) and the corner index."""
    c = HierarchicalContour(ContourSettings(q=q, q_b=q_b))
    c.reset(RIG)
    ax, ay = paper1_axes()
    kc = c.ref.corner_k["right"]
    n = len(c.ref)
    X, U = np.zeros((n, 2)), np.zeros((n, 2))
    applied = None
    for k in range(n):
        X[k] = ax.x_mm, ay.x_mm
        u = c.step(Sample(k, k * 1e-3, [ax.x_mm, ay.x_mm], INDEX, applied=applied))
        if kc <= k < kc + hold_x_samples:
            u = [-10.0, u[1]]
        applied = list(u)
        U[k] = u
        ax.step(u[0])
        ay.step(u[1])
    w = slice(kc, kc + 300)
    d = c.path.distance(X)
    return {"X": X, "U": U, "kc": kc, "true_um": float(d[w].max() * 1e3),
            "overshoot_um": float((X[w, 0].max() - APEX_X_MM) * 1e3), "ctl": c}


@pytest.fixture(scope="module")
def runs():
    return {"I": closed_loop(*CASE_I), "IV": closed_loop(*CASE_IV), "V": closed_loop(*CASE_V),
            "V held": closed_loop(*CASE_V, hold_x_samples=2), "IV held": closed_loop(*CASE_IV, hold_x_samples=2)}


def test_feedforward_asks_for_the_reversal_in_one_sample_then_brakes(runs):
    c = runs["I"]["ctl"]
    kc = runs["I"]["kc"]
    (a1, a2, a3), b1 = c.ax, c.bx[0]
    r = c.ref.x
    ff = [(r[k + 1] + a1 * r[k] + a2 * r[k - 1] + a3 * r[k - 2]) / b1 for k in range(kc - 2, kc + 3)]
    assert abs(ff[0]) < 1e-6 and abs(ff[4]) < 1e-6         # zero on the straight edges (x'' = 0)
    assert ff[1] < -100                                     # the reversal, asked for in one sample
    assert ff[2] > 50 and ff[3] > 0                         # then the brake
    assert ff[2] + ff[3] > 0.85 * abs(ff[1])
    # a(z) = (z - 1)^2 (z - p): over the corner the three add up to (1 - p) x the step in x per sample
    dv = (r[kc + 3] - r[kc + 2]) - (r[kc - 2] - r[kc - 3])
    assert sum(ff[1:4]) == pytest.approx((1 - c.mx.p) * dv / b1, rel=1e-6)


def test_weak_axial_weight_lets_the_brake_push_x_outward(runs):
    kc = runs["I"]["kc"]
    assert runs["I"]["U"][kc - 1, 0] == -10.0 and runs["V"]["U"][kc - 1, 0] == -10.0   # the clipped reversal
    assert runs["I"]["U"][kc, 0] == -10.0          # case I: the feedback overrides the brake
    assert runs["V"]["U"][kc, 0] == 10.0           # case V: eq. (25) pushes x outward at the corner


def test_case_v_true_error_is_its_overshoot_past_the_apex(runs):
    I, V = runs["I"], runs["V"]
    assert V["overshoot_um"] > 1.7 * I["overshoot_um"]
    assert V["true_um"] == pytest.approx(V["overshoot_um"], rel=0.05)
    assert V["true_um"] > I["true_um"]


def test_without_the_push_the_true_error_falls_as_paper_i_reports(runs):
    I = runs["I"]["true_um"]
    assert runs["V held"]["overshoot_um"] == pytest.approx(runs["I"]["overshoot_um"], rel=0.02)
    assert runs["V held"]["true_um"] <= 0.7 * I
    assert runs["IV held"]["true_um"] <= 0.7 * I
    assert runs["IV"]["true_um"] < I               # IV (q_b = 1e-2) falls even unforced, V does not


def test_a_resume_on_a_steady_edge_starts_the_law_from_the_state_it_is_in():
    """Reset mid-edge, the axes tracking steadily: the resumed law's first command is what the
    law running on would ask (its histories start from the errors as they are and the volts as
    applied). Zeroed histories made the error look like a step from 0 to e, and the command
    another: that kick is what the gateway's ramp had to absorb."""
    s = ContourSettings(q=CASE_V[0], q_b=CASE_V[1])
    on, back = HierarchicalContour(s), HierarchicalContour(s)
    on.reset(RIG)
    back.reset(RIG)
    ax, ay = paper1_axes()
    K = on.ref.corner_k["right"] - 400                 # on the edge into the right corner
    applied = None
    for k in range(K):
        smp = Sample(k, k * 1e-3, [ax.x_mm, ay.x_mm], INDEX, applied=applied)
        u = on.step(smp)
        back.step(smp)
        applied = list(u)
        ax.step(u[0])
        ay.step(u[1])
    smp = Sample(K, K * 1e-3, [ax.x_mm, ay.x_mm], INDEX, applied=applied, resumed=True)
    want = on.step(smp)
    back.resume(smp)
    got = back.step(smp)
    assert max(abs(a - b) for a, b in zip(want, got)) < 0.3, (want, got)
