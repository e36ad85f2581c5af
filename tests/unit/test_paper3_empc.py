"""Paper III's explicit MPC: a small grid built through ``hil build empc`` (Dask LocalCluster, torch),
the deployed numpy network checked against fresh NMPC solves, the artifact's refusals, resume and
determinism of the grid, the clamping of inputs outside the domain."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from controllers.empc import (DOMAIN, EMPHASES, EmpcArtifactError, EmpcSpec, ExplicitMpc, Network, artifact_path,
                              cache_dir)
from controllers.nmpc import INPUTS, Nmpc

SMALL = ["--points-per-axis", "3", "--validation-points", "200", "--train-scale", "0.2"]
SPEC = EmpcSpec(points_per_axis=3, validation_points=200, train_scale=0.2)


def hil(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "experiments", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def built():
    r = hil("build", "empc", *SMALL, "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def fresh_points(n, seed):
    rng = np.random.default_rng(seed)
    return [[float(rng.uniform(*DOMAIN[k])) for k in INPUTS] for _ in range(n)]


def test_the_build_reports_every_solve_and_the_figures(built):
    assert built["key"] == SPEC.key() and built["path"] == str(artifact_path(SPEC))
    for e in EMPHASES:
        s = built["solves"][e]
        assert s["grid_points"] == SPEC.grid_points(e) and s["held_out_points"] == 200
        assert s["grid_failed"] == 0 and s["held_out_failed"] == 0        # counted, and here none
        for net in ("paper", "large"):
            f = built["figures"][e][net]
            assert f["held_out"]["points"] == 200
            # the fit itself, for both networks (measured: velocity 0.004-0.005 V; force on its grid
            # 0.75-1.4 V; the 3-point grid is too coarse for the force law between its points)
            assert f["grid"]["max_err_V"] < (0.01 if e == "velocity" else 2.0), (e, net, f)
            if e == "velocity":
                assert f["held_out"]["max_err_V"] < 0.01, (e, net, f)
    assert sum(built["workers"].values()) == sum(SPEC.grid_points(e) + 200 for e in EMPHASES)


def test_the_network_against_fresh_nmpc_solves(built):
    """Off-grid points the build never saw: the velocity emphasis (a function of dV_r and V_ref
    alone) is already within Paper III's 0.02 V class on this 3-point grid; the force emphasis' figures
    in the artifact are what fresh solves give (its own accuracy needs the full grid: docs/paper3-offline.md)."""
    e = ExplicitMpc.for_spec(SPEC, "paper")
    n = Nmpc(SPEC.model, SPEC.nmpc)
    errs = {k: [] for k in EMPHASES}
    for x in fresh_points(200, seed=123):
        for emph in EMPHASES:
            u, ok = n.solve(*x, q_dF=SPEC.q_dF(emph), warm=np.zeros(SPEC.nmpc.control_steps))
            assert ok
            ev = e(emph, x)
            assert not ev.clamped and abs(ev.u_V) <= 10.0
            errs[emph].append(abs(ev.u_V - u[0]))
    assert max(errs["velocity"]) <= 0.05, max(errs["velocity"])
    rec = built["figures"]["force"]["paper"]["held_out"]
    # the stated held-out RMS is what 200 fresh points show, within sampling spread: the errors are
    # heavy-tailed (a few held-out points near 8 V carry the stated RMS; 200 fresh cold-started
    # solves gave 0.25-0.47 V against its 0.77 V over three seeds), so the band is wide
    rms = math.sqrt(np.mean(np.square(errs["force"])))
    assert 0.25 * rec["rms_err_V"] <= rms <= 3.0 * rec["rms_err_V"] + 0.05, (rms, rec)


def test_folded_numpy_evaluation_equals_the_trained_sigmoid_network():
    rng = np.random.default_rng(0)
    layers = [(rng.normal(size=(7, 5)), rng.normal(size=7)), (rng.normal(size=(4, 7)), rng.normal(size=4)),
              (rng.normal(size=(1, 4)), rng.normal(size=1))]
    lo = np.array([DOMAIN[k][0] for k in INPUTS])
    hi = np.array([DOMAIN[k][1] for k in INPUTS])
    net = Network(layers, lo, hi, 10.0)
    sig = lambda a: 1.0 / (1.0 + np.exp(-a))       # noqa: E731
    for x in fresh_points(20, seed=5):
        a = 2.0 * (np.array(x) - lo) / (hi - lo) - 1.0
        for W, b in layers[:-1]:
            a = sig(W @ a + b)
        ref = float(np.clip(10.0 * (layers[-1][0] @ a + layers[-1][1])[0], -10, 10))
        assert net(x).u_V == pytest.approx(ref, abs=1e-12)
        assert net.batch(np.array([x]))[0][0] == pytest.approx(ref, abs=1e-12)


def test_inputs_outside_the_domain_are_clamped_and_flagged(built):
    e = ExplicitMpc.for_spec(SPEC)
    inside = [0.0, 500.0, 0.01, 600.0, 0.0]
    assert not e("force", inside).clamped
    for i, k in enumerate(INPUTS):
        lo, hi = DOMAIN[k]
        for v, edge in ((hi + abs(hi - lo), hi), (lo - abs(hi - lo), lo), (float("nan"), None)):
            x = list(inside)
            x[i] = v
            ev = e("force", x)
            assert ev.clamped, (k, v)
            if edge is not None:
                x[i] = edge
                assert ev.u_V == e("force", x).u_V


def test_a_missing_or_foreign_artifact_is_refused_with_the_build_command(built, tmp_path):
    other = EmpcSpec(points_per_axis=2, validation_points=200)
    with pytest.raises(EmpcArtifactError, match="hil build empc --points-per-axis 2 --validation-points 200"):
        ExplicitMpc.for_spec(other)
    bad = tmp_path / "empc.npz"
    bad.write_bytes(b"not an artifact")
    with pytest.raises(EmpcArtifactError, match="not a readable"):
        ExplicitMpc(bad)
    with pytest.raises(EmpcArtifactError, match="no network"):
        ExplicitMpc(artifact_path(SPEC), "huge")
    # an artifact copied under another key is refused too
    foreign = artifact_path(other)
    foreign.parent.mkdir(parents=True, exist_ok=True)
    foreign.write_bytes(artifact_path(SPEC).read_bytes())
    try:
        with pytest.raises(EmpcArtifactError, match="built for key"):
            ExplicitMpc.for_spec(other)
    finally:
        foreign.unlink()


def test_a_stopped_build_resumes_and_the_grid_is_deterministic(built):
    folder = cache_dir() / f"grid-{SPEC.grid_key()}"
    chunks = sorted(folder.glob("grid-*.npz"))
    assert len(chunks) >= 4
    gone = [chunks[1], chunks[-1]]
    before = {p.name: np.load(p)["u0"].copy() for p in gone}
    for p in gone:
        p.unlink()
    r = hil("build", "empc", *SMALL, "--workers", "1", "--grid-only", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    again = json.loads(r.stdout)
    assert again["chunks_solved_now"] == 2            # only what was missing
    for p in gone:
        assert np.array_equal(np.load(p)["u0"], before[p.name])       # bit for bit, on another worker count
    assert sum(again["workers"].values()) == sum(len(b) for b in before.values())


def test_bad_arguments_are_refused_before_anything_runs():
    r = hil("build", "empc", "--points-per-axis", "40")
    assert r.returncode == 2 and "points_per_axis = 40: allowed 2..16" in r.stderr
    r = hil("build", "empc", "--workers", "0")
    assert r.returncode == 2 and "--workers 0: allowed 1..256" in r.stderr
    r = hil("build", "empc", "--set", "slope=1")
    assert r.returncode == 2 and "--set slope: unknown setting; allowed: the model's" in r.stderr
    r = hil("build", "empc", "--set", "q_dF_max=-1")
    assert r.returncode == 2 and "q_dF_max" in r.stderr


def test_another_paste_is_another_artifact_and_its_command_says_so():
    from controllers.extrusion import ExtrusionModel
    other = EmpcSpec(model=ExtrusionModel(slope_um_s_per_N=0.0433, offset_um_s=-12.5))
    assert other.key() != EmpcSpec().key() and other.grid_key() != EmpcSpec().grid_key()
    with pytest.raises(EmpcArtifactError, match=r"hil build empc --set slope_um_s_per_N=0.0433 --set offset_um_s=-12.5"):
        ExplicitMpc.for_spec(other)


def test_bench_prints_the_figures_it_promises(built):
    r = hil("bench", "empc", *SMALL, "--grid-bench-points", "64", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    b = json.loads(r.stdout)
    for k in ("us_per_eval", "us_per_nmpc", "speedup", "max_err_V_velocity", "max_err_V_force", "p99_err_V_velocity",
              "p99_err_V_force", "grid_points_per_s_1_worker", "grid_points_per_s_2_workers"):
        assert isinstance(b[k], float) and b[k] > 0, k
    assert b["speedup"] == pytest.approx(b["us_per_nmpc"] / b["us_per_eval"], rel=0.01)
    assert set(b["speedup_by_solver"]) == {"sqp", "ipopt"}                   # against both solvers, one run
    c = b["eval_cost"]                                                       # per call, as the loop meets it
    assert c["calls"] == 50_000 and 0 < c["us_median"] <= c["us_p99"] <= c["us_p999"] <= c["us_max"]
    assert c["p999_pct_of_period"] == pytest.approx(c["us_p999"] / 10.0, abs=1e-3)
    assert c["p999_below_1pct_of_period"] == (c["us_p999"] < 10.0)
    for e in ("velocity", "force"):                                          # worst case on the grid and off it
        assert b[f"grid_max_err_V_{e}"] == built["figures"][e]["paper"]["grid"]["max_err_V"]
    assert b["max_err_V_force"] == built["figures"]["force"]["paper"]["held_out"]["max_err_V"]


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path):
    import os
    env = {**os.environ, "HIL_CACHE": str(tmp_path),            # nothing cached: the build needs the cluster
           "HIL_SCHEDULER_TIMEOUT_S": "1"}                         # (10 s by default)
    r = subprocess.run([sys.executable, "-m", "experiments", "build", "empc", "--points-per-axis", "2",
                        "--scheduler", "tcp://127.0.0.1:9"], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 1
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9 within 1 s" in r.stderr, r.stderr[-1500:]
