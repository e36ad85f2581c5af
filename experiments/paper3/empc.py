"""``hil build empc`` and ``hil bench empc``: Paper III's explicit MPC, built off line.

1. **The grid** (Paper III section 5): an equidistant grid of ``points_per_axis`` points on each of
   the NMPC's five inputs over :data:`controllers.empc.DOMAIN`, for each emphasis of eq. (14), each
   point solved by the NMPC of eq. (13) (:class:`controllers.nmpc.Nmpc`, CasADi + IPOPT). The points
   are cut into chunks of ``chunk_points`` consecutive grid points, one Dask task each, solved in
   order and warm-started from the previous point of the chunk (the first one from 0 V), so a chunk's
   answer does not depend on where or when it ran: the build is deterministic. The NMPC is built once
   per worker process. Every finished chunk is written to the cache at once, so a stopped build
   resumes where it stopped. A solve IPOPT does not report as successful is retried from 0 V and
   from both bounds; one that still fails is kept out of the training, counted and reported.
2. **Held-out points**: ``validation_points`` per emphasis drawn uniformly over the domain (seeded),
   solved the same way (and cached the same way).
3. **The networks** (torch, float64): for each emphasis, Paper III's one hidden layer of 20 sigmoid
   units and a larger one (:data:`controllers.empc.NETWORKS`), inputs normalised to [-1, 1], output
   to ``u / u_max``. The loss is the squared error of the *clamped* output (the deployed network
   clamps to +-u_max), so where the NMPC sits on a bound the network may go past it: most of the
   domain saturates, and the network spends its units on the band between. Adam, then L-BFGS on
   the squared error, then L-BFGS on its fourth power (:data:`controllers.empc.TRAINING`).
4. **The artifact** (:mod:`controllers.empc`), with the training and held-out figures in its meta.

The cluster is a ``distributed.LocalCluster`` of ``--workers`` processes by default, or the scheduler
at ``--scheduler ADDRESS`` (``tcp://host:8786``): the workers there need this package installed
(``pip install .``) and ``HIL_CACHE`` is only read by the client, which writes every chunk.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from controllers.empc import DOMAIN, EMPC_FORMAT, EMPHASES, EmpcSpec, ExplicitMpc, Network, artifact_path, cache_dir
from controllers.extrusion import ExtrusionModel
from controllers.nmpc import INPUTS, Nmpc, NmpcSettings, rk4_step
from hilconf import SettingsError, artifacts, parse_pairs

from ..cluster import SchedulerError, dask_client
from ..registry import Experiment, experiment

_SOLVERS: dict = {}          # per worker process: the NMPC built once for a grid key
def _solver(spec):
    key = spec.grid_key()
    if key not in _SOLVERS:
        _SOLVERS.clear()
        _SOLVERS[key] = Nmpc(spec.model, spec.nmpc)
    return _SOLVERS[key]


def solve_points(spec, emphasis: str, X: np.ndarray) -> dict:
    """One task: the NMPC's first move (V) at each row of ``X`` (n, 5), in order, warm-started from
    the previous row (the first from 0 V); a failed solve is retried from 0 V and both bounds."""
    n = _solver(spec)
    q = spec.q_dF(emphasis)
    umax = spec.nmpc.u_max_V
    m = spec.nmpc.control_steps
    u0 = np.empty(len(X))
    ok = np.zeros(len(X), dtype=bool)
    retried = 0
    t0 = time.perf_counter()
    warm = np.zeros(m)
    for i, x in enumerate(X):
        u, good = n.solve(*(float(v) for v in x), q_dF=q, warm=warm)
        if not good:
            for start in (0.0, umax, -umax):
                retried += 1
                u, good = n.solve(*(float(v) for v in x), q_dF=q, warm=np.full(m, start))
                if good:
                    break
        u0[i] = u[0]
        ok[i] = good
        warm = np.concatenate([u[1:], u[-1:]]) if good else np.zeros(m)
    return {"u0": u0, "ok": ok, "retried": retried, "s": time.perf_counter() - t0,
            "where": f"{socket.gethostname()}:{os.getpid()}"}


def grid_points(spec, emphasis: str) -> np.ndarray:
    """All points of one emphasis' grid (n, 5), the last input fastest."""
    mesh = np.meshgrid(*spec.axes(emphasis), indexing="ij")
    return np.column_stack([g.ravel() for g in mesh])


def validation_inputs(spec) -> np.ndarray:
    """The held-out points: uniform over the domain, seeded, never on the grid's lines by design."""
    rng = np.random.default_rng(spec.seed + 7919)
    lo = np.array([DOMAIN[k][0] for k in INPUTS])
    hi = np.array([DOMAIN[k][1] for k in INPUTS])
    return lo + (hi - lo) * rng.random((spec.validation_points, len(INPUTS)))


class Solved:
    """The cached answers of one point set (the grid, or the held-out points), by chunk."""

    def __init__(self, folder: Path, spec, X: dict, label: str):
        self.folder, self.spec, self.X, self.label = folder, spec, X, label
        self.chunks = [(e, a, min(a + spec.chunk_points, len(X[e]))) for e in X
                       for a in range(0, len(X[e]), spec.chunk_points)]

    def path(self, e: str, a: int) -> Path:
        return self.folder / f"{self.label}-{e}-{a:08d}.npz"

    def missing(self) -> list:
        out = []
        for e, a, b in self.chunks:
            try:
                with np.load(self.path(e, a), allow_pickle=False) as z:
                    if len(z["u0"]) == b - a:
                        continue
            except (OSError, ValueError, KeyError):
                pass
            out.append((e, a, b))
        return out

    def solve(self, client_factory, progress: bool, where: dict) -> dict:
        """Solve the missing chunks on the cluster, writing each as it finishes."""
        todo = self.missing()
        done_pts = sum(b - a for _, a, b in self.chunks) - sum(b - a for _, a, b in todo)
        stats = {"chunks": len(self.chunks), "chunks_solved_now": len(todo), "solve_s": 0.0}
        if todo:
            from distributed import as_completed
            from tqdm import tqdm
            t0 = time.perf_counter()
            total = sum(b - a for _, a, b in self.chunks)
            with client_factory() as client, tqdm(total=total, initial=done_pts, unit="solve", file=sys.stderr,
                                                  desc=f"{self.label}: NMPC solves", disable=not progress,
                                                  smoothing=0.1) as bar:
                spec_f = client.scatter(self.spec, broadcast=True)
                futs = {client.submit(solve_points, spec_f, e, self.X[e][a:b], pure=False): (e, a, b) for e, a, b in todo}
                for fut in as_completed(futs):
                    e, a, b = futs[fut]
                    r = fut.result()
                    artifacts.write_atomic(self.path(e, a), lambda tmp, r=r: np.savez(
                        tmp, u0=r["u0"], ok=r["ok"], retried=r["retried"], s=r["s"]))
                    where[r["where"]] = where.get(r["where"], 0) + (b - a)
                    bar.update(b - a)
            stats["solve_s"] = round(time.perf_counter() - t0, 2)
        return stats

    def load(self) -> dict:
        out = {}
        for emph in self.X:
            parts = [np.load(self.path(e, a), allow_pickle=False) for e, a, _ in self.chunks if e == emph]
            out[emph] = {"u0": np.concatenate([p["u0"] for p in parts]), "ok": np.concatenate([p["ok"] for p in parts]),
                         "retried": int(sum(int(p["retried"]) for p in parts)),
                         "cpu_s": float(sum(float(p["s"]) for p in parts))}
        return out


def train_network(X: np.ndarray, u: np.ndarray, hidden: tuple, u_max: float, seed: int, lo, hi, used=None,
                  adam_steps: int = 1500, lbfgs_steps: int = 2000, l4_steps: int = 0) -> tuple[list, dict]:
    """Fit one network (torch, float64) to ``u(X)`` with the clamp-aware loss; its layers as numpy.
    Inputs not in ``used`` (a mask) are not the network's: their first-layer weights are zero."""
    import torch

    torch.manual_seed(seed)
    used = np.ones(X.shape[1], dtype=bool) if used is None else np.asarray(used, dtype=bool)
    X, lo, hi = X[:, used], np.asarray(lo)[used], np.asarray(hi)[used]
    Xn = torch.tensor(2.0 * (X - lo) / (hi - lo) - 1.0, dtype=torch.float64)
    y = torch.tensor(u / u_max, dtype=torch.float64)
    top = y >= 1.0 - 1e-6
    bot = y <= -1.0 + 1e-6
    layers, n_in = [], X.shape[1]
    for h in hidden:
        layers += [torch.nn.Linear(n_in, h), torch.nn.Sigmoid()]
        n_in = h
    layers.append(torch.nn.Linear(n_in, 1))
    net = torch.nn.Sequential(*layers).double()

    def loss_fn(power: int = 2, scale: float = 1.0):
        out = net(Xn).squeeze(1)
        r = out - y
        r = torch.where(top & (out > 1.0), torch.zeros_like(r), r)     # past a bound the NMPC sits on: free
        r = torch.where(bot & (out < -1.0), torch.zeros_like(r), r)
        return torch.mean((r / scale) ** power)

    def lbfgs(steps: int, tol_grad: float, tol_change: float, **loss_kw) -> None:
        opt = torch.optim.LBFGS(net.parameters(), lr=1.0, max_iter=steps, history_size=50,
                                line_search_fn="strong_wolfe", tolerance_grad=tol_grad, tolerance_change=tol_change)

        def closure():
            opt.zero_grad()
            loss = loss_fn(**loss_kw)
            loss.backward()
            return loss

        opt.step(closure)

    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, adam_steps)
    for _ in range(adam_steps):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
        sched.step()
    lbfgs(lbfgs_steps, 1e-12, 1e-15)
    if l4_steps:                 # then the fourth power of the RMS-scaled error: the largest errors weigh more
        lbfgs(l4_steps, 1e-14, 1e-18, power=4, scale=float(torch.sqrt(loss_fn().detach())))
    lin = [m for m in net if isinstance(m, torch.nn.Linear)]
    out = [(m.weight.detach().numpy().copy(), m.bias.detach().numpy().copy()) for m in lin]
    W0 = np.zeros((out[0][0].shape[0], len(used)))
    W0[:, used] = out[0][0]
    out[0] = (W0, out[0][1])
    return out, {"train_loss": float(loss_fn().detach()), "parameters": int(sum(p.numel() for p in net.parameters()))}


def _errors(err: np.ndarray) -> dict:
    if len(err) == 0:
        return {"max_err_V": None, "p99_err_V": None, "rms_err_V": None, "points": 0}
    return {"max_err_V": round(float(err.max()), 5), "p99_err_V": round(float(np.percentile(err, 99)), 5),
            "rms_err_V": round(float(np.sqrt(np.mean(err * err))), 5), "points": int(len(err))}


def build(spec, workers: int = 2, scheduler: str | None = None, progress: bool = True, force: bool = False,
          grid_only: bool = False) -> dict:
    """Build (or find) the explicit MPC artifact for ``spec``; a summary dict. ``grid_only``: solve
    (or resume) the grid and the held-out points, and stop before training."""

    path = artifact_path(spec)
    if path.is_file() and not force and not grid_only:
        e = ExplicitMpc(path)
        return {**e.meta, "path": str(path), "cached": True}
    t_start = time.perf_counter()
    folder = cache_dir() / f"grid-{spec.grid_key()}"
    where: dict = {}
    factory = lambda: dask_client(workers, scheduler)         # noqa: E731 - started only if a chunk is missing
    grid = Solved(folder, spec, {e: grid_points(spec, e) for e in EMPHASES}, "grid")
    g_stats = grid.solve(factory, progress, where)
    vfolder = cache_dir() / f"val-{spec.grid_key()}-{spec.seed}-{spec.validation_points}"
    val = Solved(vfolder, replace(spec, chunk_points=max(1, min(spec.chunk_points, spec.validation_points // 4 or 1))),
                 {e: validation_inputs(spec) for e in EMPHASES}, "held-out")
    v_stats = val.solve(factory, progress, where)
    G, V = grid.load(), val.load()
    if grid_only:
        return _grid_only_summary(spec, folder, G, V, g_stats, v_stats, where)
    t_train = time.perf_counter()
    arrays, figures = _train_networks(spec, grid.X, val.X, G, V, progress)
    train_s = time.perf_counter() - t_train
    meta = {**_spec_meta(spec), "solves": _solves_summary(G, V), "figures": figures,
            "grid_solve_s": g_stats["solve_s"], "held_out_solve_s": v_stats["solve_s"],
            "chunks_solved_now": g_stats["chunks_solved_now"] + v_stats["chunks_solved_now"],
            "train_s": round(train_s, 2), "build_s": round(time.perf_counter() - t_start, 2),
            "workers": {k: v for k, v in sorted(where.items())}, "scheduler": scheduler or f"LocalCluster({workers})"}
    artifacts.write_atomic(path, lambda tmp: np.savez(tmp, meta=json.dumps(meta), **arrays))
    return {**meta, "path": str(path), "cached": False}


def _grid_only_summary(spec, folder: Path, G: dict, V: dict, g_stats: dict, v_stats: dict, where: dict) -> dict:
    """What ``build(grid_only=True)`` returns: the grid's key and counts, its chunks, the failed solves, the workers."""
    return {"grid_key": spec.grid_key(), "grid_counts": {e: spec.counts(e) for e in EMPHASES},
            "chunks": g_stats["chunks"] + v_stats["chunks"],
            "chunks_solved_now": g_stats["chunks_solved_now"] + v_stats["chunks_solved_now"],
            "failed": {e: int((~G[e]["ok"]).sum()) + int((~V[e]["ok"]).sum()) for e in EMPHASES},
            "grid_folder": str(folder), "workers": {k: v for k, v in sorted(where.items())}}


def _train_networks(spec, GX: dict, VX: dict, G: dict, V: dict, progress: bool) -> tuple[dict, dict]:
    """Every emphasis' networks trained on its grid's good solves: their layers (the artifact's arrays) and
    their figures (errors in V on the grid and the held-out points)."""
    lo = [DOMAIN[k][0] for k in INPUTS]
    hi = [DOMAIN[k][1] for k in INPUTS]
    umax = spec.nmpc.u_max_V
    arrays, figures = {}, {}
    from tqdm import tqdm
    jobs = [(e, n, h) for e in EMPHASES for n, h in spec.networks]
    for emph, name, hidden in tqdm(jobs, desc="training (torch)", unit="net", file=sys.stderr, disable=not progress):
        g, v = G[emph], V[emph]
        layers, tr = train_network(GX[emph][g["ok"]], g["u0"][g["ok"]], tuple(hidden), umax, spec.seed, lo, hi,
                                   spec.used(emph), **spec.training()[emph])
        for i, (W, b) in enumerate(layers):
            arrays[f"{emph}/{name}/W{i}"], arrays[f"{emph}/{name}/b{i}"] = W, b
        net = Network(layers, lo, hi, umax)
        ug, _ = net.batch(GX[emph])
        uv, _ = net.batch(VX[emph])
        figures.setdefault(emph, {})[name] = {
            "hidden": list(hidden), **tr,
            "grid": _errors(np.abs(ug - g["u0"])[g["ok"]]),
            "held_out": _errors(np.abs(uv - v["u0"])[v["ok"]])}
    return arrays, figures


def _solves_summary(G: dict, V: dict) -> dict:
    """Per emphasis: the grid's and the held-out points' solves, failed and retried ones, the grid's CPU s."""
    return {e: {"grid_points": int(len(G[e]["ok"])), "grid_failed": int((~G[e]["ok"]).sum()),
                "grid_retried": G[e]["retried"], "grid_cpu_s": round(G[e]["cpu_s"], 2),
                "held_out_points": int(len(V[e]["ok"])), "held_out_failed": int((~V[e]["ok"]).sum()),
                "held_out_retried": V[e]["retried"]} for e in EMPHASES}


def _spec_meta(spec) -> dict:
    """The artifact's meta that ``spec`` alone gives: its format, keys, inputs and domain, output bounds (V), training."""
    umax = spec.nmpc.u_max_V
    return {"format": EMPC_FORMAT, "key": spec.key(), "grid_key": spec.grid_key(), "inputs": list(INPUTS),
            "domain": {k: list(DOMAIN[k]) for k in INPUTS}, "activation": "sigmoid", "output": "V_c_V",
            "u_max_V": umax, "output_clamp_V": [-umax, umax], "emphases": {e: spec.q_dF(e) for e in EMPHASES},
            "networks": [[n, list(h)] for n, h in spec.networks], "training": spec.training(), "train_scale": spec.train_scale,
            "model": asdict(spec.model), "nmpc": asdict(spec.nmpc),
            "points_per_axis": spec.points_per_axis, "grid_counts": {e: spec.counts(e) for e in EMPHASES},
            "network_inputs": {e: [k for k, u in zip(INPUTS, spec.used(e)) if u] for e in EMPHASES},
            "chunk_points": spec.chunk_points,
            "validation_points": spec.validation_points, "seed": spec.seed}


def spec_from_args(args):
    """The EmpcSpec of the command line; ``--set`` pairs go to the model or the NMPC settings."""
    from dataclasses import fields

    model_keys = {f.name for f in fields(ExtrusionModel)}
    nmpc_keys = {f.name for f in fields(NmpcSettings)}
    pairs = {"model": [], "nmpc": []}
    for kv in args.settings:
        k = kv.partition("=")[0].strip()
        if k in model_keys:
            pairs["model"].append(kv)
        elif k in nmpc_keys:
            pairs["nmpc"].append(kv)
        else:
            raise ValueError(f"--set {k}: unknown setting; allowed: the model's {', '.join(sorted(model_keys))}; "
                             f"the NMPC's {', '.join(sorted(nmpc_keys))}")
    try:
        kw = {"model": parse_pairs(ExtrusionModel, pairs["model"]), "nmpc": parse_pairs(NmpcSettings, pairs["nmpc"])}
    except SettingsError as e:
        raise ValueError(str(e)) from None
    if args.points_per_axis is not None:
        kw["points_per_axis"] = args.points_per_axis
    if args.validation_points is not None:
        kw["validation_points"] = args.validation_points
    if args.train_scale is not None:
        kw["train_scale"] = args.train_scale
    return EmpcSpec(**kw)


def _add_build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="KEY=VALUE",
                   help="the nominal model (slope_um_s_per_N, offset_um_s, l0_mm, ...: hil identify paste gives the "
                        "paste's line) or the NMPC (q_dV_max, q_dF_max, R, solver, ...); the artifact is keyed by them")
    p.add_argument("--points-per-axis", type=int, default=None, metavar="N",
                   help="the grids' base resolution (default 6: velocity 192x48 over dV_r, V_ref; force 6x24x6x24x6 points)")
    p.add_argument("--validation-points", type=int, default=None, metavar="K",
                   help="held-out points per emphasis (default 2000)")
    p.add_argument("--train-scale", type=float, default=None, metavar="S",
                   help="every training stage's steps times S (default 1; 0.2 for a quick trial build)")
    p.add_argument("--workers", type=int, default=2, metavar="W", help="LocalCluster worker processes (default 2)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:8786) instead of a LocalCluster")


def _check_args(args, cmd: str) -> str | None:
    if args.workers < 1 or args.workers > 256:
        return f"{cmd}: error: --workers {args.workers}: allowed 1..256"
    try:
        spec_from_args(args)
    except ValueError as e:
        return f"{cmd}: error: {e}"
    return None


@experiment
class BuildEmpc(Experiment):
    """Paper III's explicit MPC: the NMPC on a grid (Dask), the networks (torch), a cached artifact"""

    verb, name = "build", "empc"

    def add_arguments(self, p):
        _add_build_args(p)
        p.add_argument("--force", action="store_true", help="train again even if the artifact exists (solves stay cached)")
        p.add_argument("--grid-only", action="store_true",
                       help="solve (or resume) the grid and held-out points, then stop before training")
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        err = _check_args(args, "hil build empc")
        if err:
            print(err, file=sys.stderr)
            return 2
        try:
            res = build(spec_from_args(args), args.workers, args.scheduler, progress=True, force=args.force,
                        grid_only=args.grid_only)
        except SchedulerError as e:
            print(f"hil build empc: error: {e}; finished chunks are kept, the next build resumes", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(res, indent=2))
            return 0
        if args.grid_only:
            print(f"grid {res['grid_key']}: {res['chunks']} chunks, {res['chunks_solved_now']} solved now, "
                  f"failed solves {res['failed']} ({res['grid_folder']})")
            return 0
        how = "found" if res["cached"] else f"built in {res['build_s']} s:"
        grids = ", ".join(f"{e} {'x'.join(map(str, c))}" for e, c in res["grid_counts"].items())
        print(f"{how} {res['path']} (grids: {grids}; {res['validation_points']} held-out points each)")
        for e, nets in res["figures"].items():
            s = res["solves"][e]
            print(f"  {e} emphasis: {s['grid_failed']} of {s['grid_points']} grid solves failed, "
                  f"{s['held_out_failed']} of {s['held_out_points']} held-out")
            for n, f in nets.items():
                print(f"    {n} {f['hidden']}: held-out max {f['held_out']['max_err_V']} V, p99 {f['held_out']['p99_err_V']} V"
                      f" (grid max {f['grid']['max_err_V']} V)")
        return 0


def _bench_networks(spec, names: list[str], X: np.ndarray, built: dict) -> dict:
    """Per deployed network: us per evaluation, its cost per call, and its held-out errors (V) per emphasis."""
    per = {}
    for net_name in names:
        e = ExplicitMpc(artifact_path(spec), net_name)
        per[net_name] = {"us_per_eval": round(bench_eval_us(e.nets["force"], X), 3),
                         "eval_cost": eval_cost_us(e.nets["force"], X)}
        for emph in EMPHASES:
            f = built["figures"][emph][net_name]["held_out"]
            per[net_name][f"max_err_V_{emph}"] = f["max_err_V"]
            per[net_name][f"p99_err_V_{emph}"] = f["p99_err_V"]
    return per


def _bench_nmpc_times(spec) -> dict:
    """us of each NMPC solve as the loop would meet it, per solver (the same sequences for both)."""
    times = {"sqp": [], "ipopt": []}
    for emph in EMPHASES:
        seqs = _closed_loop_points(spec, emph, starts=4, steps=100, seed=spec.seed + 1)
        for solver in times:
            times[solver].append(bench_nmpc_us(replace(spec, nmpc=replace(spec.nmpc, solver=solver)), emph, seqs))
    return {k: np.concatenate(v) for k, v in times.items()}


def _bench_headline(spec, network: str, per: dict, t: dict, built: dict) -> dict:
    """The headline figures for ``network``: us per evaluation and per NMPC solve, the speed-ups, its errors (V)."""
    out = {}
    ev = per[network]["us_per_eval"]
    default = spec.nmpc.solver
    out["us_per_eval"] = ev
    out["us_per_nmpc"] = round(float(np.median(t[default])), 1)
    out["nmpc_solver"] = default
    out["speedup"] = round(out["us_per_nmpc"] / ev, 1)
    out["eval_cost"] = per[network]["eval_cost"]          # per call: the p99.9 against 1 % of the period
    out["speedup_by_solver"] = {k: round(float(np.median(v)) / ev, 1) for k, v in t.items()}
    out["nmpc_by_solver"] = {k: {"us_median": round(float(np.median(v)), 1), "us_p99": round(float(np.percentile(v, 99)), 1),
                                 "us_max": round(float(v.max()), 1), "speedup": round(float(np.median(v)) / ev, 1),
                                 "solves": int(len(v))} for k, v in t.items()}
    for k in ("max_err_V_velocity", "max_err_V_force", "p99_err_V_velocity", "p99_err_V_force"):
        out[k] = per[network][k]
    for emph in EMPHASES:                   # the worst case on the grid's own points, beside the held-out one
        out[f"grid_max_err_V_{emph}"] = built["figures"][emph][network]["grid"]["max_err_V"]
    return out


def _bench_grid(spec, points: int, say) -> dict:
    """The grid's throughput (NMPC solves per s) on 1 and 2 workers, its scaling, and the CPUs."""
    say("bench: grid throughput, 1 worker ...")
    r1 = bench_grid_rate(spec, 1, points)
    say("bench: grid throughput, 2 workers ...")
    r2 = bench_grid_rate(spec, 2, points)
    return {"grid_points_per_s_1_worker": round(r1, 1), "grid_points_per_s_2_workers": round(r2, 1),
            "grid_scaling_2_over_1": round(r2 / r1, 3), "cpus": os.cpu_count()}


def _closed_loop_points(spec, emphasis: str, starts: int, steps: int, seed: int) -> list[list[tuple]]:
    """Sequences of NMPC inputs as the loop meets them: the nominal model (RK4 at the NMPC's step)
    driven by the NMPC's first move from random starts in the domain, references held."""
    m, s = spec.model, spec.nmpc
    n = Nmpc(m, s)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(starts):
        x = [float(rng.uniform(*DOMAIN[k])) for k in INPUTS]
        x[0] *= 0.2                                        # start near the reference speed
        dV, F, V_ref, F_ref, d = x
        seq = []
        for _k in range(steps):
            seq.append((dV, F, V_ref, F_ref, d))
            u = float(n.solve(dV, F, V_ref, F_ref, d, q_dF=spec.q_dF(emphasis))[0][0])
            h = s.dt_s / s.substeps
            for _j in range(s.substeps):
                dV, F = rk4_step(m, h, dV, F, V_ref, d, u)
            F = min(max(F, DOMAIN["F_r_N"][0]), DOMAIN["F_r_N"][1])
        out.append(seq)
    return out


def bench_nmpc_us(spec, emphasis: str, seqs) -> np.ndarray:
    """us of each warm-started NMPC solve along closed-loop sequences (the warm start the on-line
    NMPC has: the previous sample's moves, shifted)."""
    n = Nmpc(spec.model, spec.nmpc)
    times = []
    for seq in seqs:
        n.solve(*seq[0], q_dF=spec.q_dF(emphasis), warm=np.zeros(spec.nmpc.control_steps))
        for x in seq[1:]:
            t0 = time.perf_counter()
            n.solve(*x, q_dF=spec.q_dF(emphasis))
            times.append(time.perf_counter() - t0)
    return np.asarray(times) * 1e6


def eval_cost_us(net, X: np.ndarray, calls: int = 50_000) -> dict:
    """The deployed network's cost per call as the loop meets it: each of ``calls`` calls timed on
    its own (``perf_counter_ns`` around one call, inputs cycling over ``X``), median, p99, p99.9
    and max in us; the p99.9 against the 1 ms period (the aim: below 1 %). The timer's own cost
    (~0.1 us) is in the figures; a stall of this VM is in the max, and in the p99.9 only if one in a
    thousand calls meets one."""
    import gc
    rows = [tuple(float(v) for v in x) for x in X]
    ns = time.perf_counter_ns
    t = np.empty(calls, np.int64)
    n = len(rows)
    for i in range(min(2000, calls)):          # warm the caches and the allocator
        net(rows[i % n])
    gc.collect()
    gc.freeze()                                # as the controller runner does before its loop
    try:
        for i in range(calls):
            x = rows[i % n]
            t0 = ns()
            net(x)
            t[i] = ns() - t0
    finally:
        gc.unfreeze()
    us = t / 1e3
    p999 = float(np.percentile(us, 99.9))
    return {"calls": calls, "us_median": round(float(np.median(us)), 3), "us_p99": round(float(np.percentile(us, 99)), 3),
            "us_p999": round(p999, 3), "us_max": round(float(us.max()), 1),
            "p999_pct_of_period": round(100.0 * p999 / 1000.0, 3), "p999_below_1pct_of_period": p999 < 10.0}


def bench_eval_us(net, X: np.ndarray, repeats: int = 5) -> float:
    """us per call of the deployed network on one input (the best of ``repeats`` passes over ``X``)."""
    rows = [tuple(float(v) for v in x) for x in X]
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x in rows:
            net(x)
        best = min(best, (time.perf_counter() - t0) / len(rows))
    return best * 1e6


def bench_grid_rate(spec, workers: int, points: int = 1024, chunk: int = 64) -> float:
    """NMPC solves per second on a LocalCluster of ``workers`` (the solver built on each worker
    first, not counted; nothing cached)."""
    from distributed import wait
    X = grid_points(spec, "force")
    X = X[np.linspace(0, len(X) - 1, points).astype(int)]
    with dask_client(workers, None) as c:
        sf = c.scatter(spec, broadcast=True)
        c.run(_solver, spec)                                     # every worker builds its NMPC once
        t0 = time.perf_counter()
        futs = [c.submit(solve_points, sf, "force", X[a:a + chunk], pure=False) for a in range(0, points, chunk)]
        wait(futs)
        dt = time.perf_counter() - t0
        for f in futs:
            f.result()
    return points / dt


@experiment
class BenchEmpc(Experiment):
    """The explicit MPC against the NMPC: us per evaluation, speed-up, held-out errors, grid throughput"""

    verb, name = "bench", "empc"

    def add_arguments(self, p):
        _add_build_args(p)
        p.add_argument("--network", default="paper", help="the deployed network the headline figures are for "
                                                          "(paper: 1x20 sigmoid; large)")
        p.add_argument("--grid-bench-points", type=int, default=1024, metavar="P",
                       help="NMPC solves per throughput measurement (default 1024)")
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        err = _check_args(args, "hil bench empc")
        if err is None and not 16 <= args.grid_bench_points <= 1_000_000:
            err = f"hil bench empc: error: --grid-bench-points {args.grid_bench_points}: allowed 16..1000000"
        if err:
            print(err, file=sys.stderr)
            return 2
        spec = spec_from_args(args)
        try:
            built = build(spec, args.workers, args.scheduler, progress=True)
        except SchedulerError as e:
            print(f"hil bench empc: error: {e}", file=sys.stderr)
            return 1
        names = [n for n, _ in spec.networks]
        if args.network not in names:
            print(f"hil bench empc: error: --network {args.network}: allowed {', '.join(names)}", file=sys.stderr)
            return 2
        say = (lambda s: print(s, file=sys.stderr))
        say("bench: closed-loop NMPC sequences ...")
        X = validation_inputs(spec)[:2000]
        out = {"artifact": str(artifact_path(spec)), "network": args.network, "points_per_axis": spec.points_per_axis}
        per = _bench_networks(spec, names, X, built)
        t = _bench_nmpc_times(spec)
        out.update(_bench_headline(spec, args.network, per, t, built))
        out["networks"] = per
        out.update(_bench_grid(spec, args.grid_bench_points, say))
        if args.json:
            print(json.dumps(out, indent=2))
        else:
            for k, v in out.items():
                print(f"{k}: {v}")
        return 0
