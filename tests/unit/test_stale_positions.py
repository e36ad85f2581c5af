"""A position whose answer was late or lost (``Sample.age`` > 0) is carried forward by the model."""
import random

import numpy as np
import pytest

from controllers.contour import ContourSettings, HierarchicalContour
from controllers.errorspace import AxisModel, PositionPredictor
from hillink.protocol import Sample
from tests.unit.inprocess import INDEX, RIG, paper1_axes
from virtual_hw.cnc import PAPER1_AXES


@pytest.mark.parametrize("age", [1, 2, 3])
def test_prediction_is_exact_on_the_model(age):
    m = AxisModel(PAPER1_AXES["tau_x_s"], PAPER1_AXES["K_x"])
    axis = paper1_axes(friction=False)[0]
    pred = PositionPredictor(m)
    rnd = random.Random(age)
    xs, u_prev = [], 0.0
    pred.reset(0.0)
    for k in range(300):
        xs.append(axis.x_mm)
        stale = k > 10 and k % 17 == 0
        got = pred.position(xs[k - age] if stale else xs[k], age if stale else 0, u_prev)
        assert got == pytest.approx(xs[k], abs=1e-12)
        u_prev = rnd.uniform(-10, 10)
        axis.step(u_prev)
    assert pred.predicted == len([k for k in range(11, 300) if k % 17 == 0])


def test_too_old_or_never_measured_values_are_used_as_they_are():
    pred = PositionPredictor(AxisModel(0.01, 1.9))
    pred.reset(1.0)
    assert pred.position(2.0, None, 5.0) == 2.0
    assert pred.position(3.0, PositionPredictor.MAX_AGE + 1, 5.0) == 3.0
    assert pred.predicted == 0


def diamond(lost: float, tell_age: bool, seed: int = 3) -> tuple[float, float, int]:
    """Case I on the diamond, in process, with a fraction ``lost`` of the samples carrying the
    previous sample's positions (age 1), told to the controller or not. Returns the steady RMS and
    the maximum of the true contour error (um) and the predicted count."""
    c = HierarchicalContour(ContourSettings(q=1e-3, q_b=0.1))
    c.reset(RIG)
    ax, ay = paper1_axes()
    rnd = random.Random(seed)
    n = len(c.ref)
    X = np.zeros((n, 2))
    prev, applied = [0.0, 0.0], None
    for k in range(n):
        X[k] = ax.x_mm, ay.x_mm
        stale = k > 5 and rnd.random() < lost
        values = list(prev) if stale else [ax.x_mm, ay.x_mm]
        ages = [1, 1] if stale and tell_age else None
        prev = [ax.x_mm, ay.x_mm]
        u = c.step(Sample(k, k * 1e-3, values, INDEX, applied=applied, ages=ages))
        applied = list(u)
        ax.step(u[0])
        ay.step(u[1])
    d = c.path.distance(X) * 1e3
    steady = d[300:c.ref.corner_k["top"] - 50]
    return float(np.sqrt(np.mean(steady ** 2))), float(d[:c.ref.moving_samples].max()), c.stats()["predicted_positions"]


def test_lost_answers_with_their_age_cost_nothing_and_without_it_they_do():
    rms0, max0, n0 = diamond(0.0, True)
    rms_told, max_told, n_told = diamond(0.08, True)
    rms_blind, max_blind, _ = diamond(0.08, False)
    assert n0 == 0 and n_told > 200                       # 8 % of ~5000 samples, both axes
    assert rms_told == pytest.approx(rms0, rel=0.1, abs=0.01)
    assert max_told == pytest.approx(max0, rel=0.03)
    assert rms_blind > 2 * rms0 + 0.1                      # a stale value taken as x(k) kicks the axis
