"""``hil build weights``: Paper III's NMPC weights re-derived by the paper's own procedure, through
the gateway against the rig (lockstep on a virtual rig), with the project's units.

Paper III section 5: with ``R = 1``,

1. ``q_dF = 0``, ``q_dV = q_dV_max``: the largest ``q_dV_max`` whose ram velocity tracking is stable;
2. ``q_dV = 0``, ``q_dF = q_dF_max``: the ``q_dF_max`` with the best force tracking over the
   operating range.

Here each candidate is one run of the ``nmpc`` controller (the on-line NMPC with the observer)
through the gateway. (1): a ram-velocity step to ``V_step`` from rest (the paste unloaded, so the
ram's own loop is what is judged); stable when, after ``settle_s``, the voltage's peak-to-peak stays
within a quarter of the range (an unstable loop limit-cycles between the bounds); a
decade sweep brackets the edge, three geometric points refine it; each run's velocity error is
reported beside it (a small weight is stable but tracks poorly: R wins). (2): force steps from rest to
200, 400 and 600 N; the score is the mean RMS force error over the hold window, a reference never
reached within one load-cell count, or a run that tripped an interlock, scoring infinity. The result, with every run's figures, is a
cached artifact keyed by the rig, the model and the NMPC settings; ``NmpcSettings``' defaults are
the values it found on ``fef-virtual`` (docs/paper3-offline.md).
"""
from __future__ import annotations

import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from controllers.fef import NmpcControllerSettings
from controllers.nmpc import NmpcSettings
from hilconf import artifacts
from hilconf.arguments import add, rig
from hiltools import launch
from hiltools.records import load

from ..registry import Experiment, experiment

WEIGHTS_VERSION = 1
V_STEP_MM_S = 0.1
V_RUN_S = 0.5
SETTLE_S = 0.2
F_REFS_N = (200.0, 400.0, 600.0)
F_RUN_S = 0.8
F_HOLD_S = (0.5, 0.8)
RESOLUTION_N = 7.0
Q_DV_DECADES = (10.0, 100.0, 1e3, 1e4, 1e5)
Q_DF_CANDIDATES = (0.1, 0.3, 1.0, 3.0, 10.0)


def cache_dir() -> Path:
    return artifacts.cache_dir("weights")


def _run(rig_arg: str, overrides: list[str], settings: list[str], duration_s: float, tag: str) -> dict:

    rig, over = launch.load_private(rig_arg, overrides, tag)
    with tempfile.TemporaryDirectory(prefix="hil-weights-") as d:
        rec = f"{d}/run.h5"
        gw, ctl = launch.run_session(rig, rig_arg, over, "lockstep", rec, duration_s, "nmpc", settings,
                                     start_devices=launch.is_virtual(rig))
        if ctl.popen.returncode != 0:
            raise RuntimeError(f"the nmpc controller failed: {''.join(ctl.errors[-5:])}")
        r = load(rec)
    names = list(r["signal_names"])
    return {"t": r["t_s"], "F": r["signals"][:, names.index("force_N")], "x": r["signals"][:, names.index("ram_mm")],
            "u": r["applied"][:, 0], "faults": sorted({e["kind"] for e in r["events"] if e["latched"]}),
            "controller": ctl.last_json()}


def velocity_trial(rig_arg: str, overrides: list[str], q: float) -> dict:
    r = _run(rig_arg, overrides, [f"q_dV_max={q}", f"schedule=[[0.0, {V_STEP_MM_S}, 0.0, 0.0]]", f"duration_s={V_RUN_S}"],
             V_RUN_S, f"wv{q:g}")
    t, x, u = r["t"], r["x"], r["u"]
    v10 = (x[10:] - x[:-10]) / (t[10:] - t[:-10])
    after = t[10:] > SETTLE_S
    err = float(np.sqrt(np.mean((v10[after] - V_STEP_MM_S) ** 2)))
    p2p = float(np.ptp(u[t > SETTLE_S]))
    stable = p2p <= 5.0 and not r["faults"]         # no limit cycle: the voltage stays off its bounds
    return {"q_dV": q, "stable": stable, "velocity_rms_err_mm_s": round(err, 5), "u_p2p_V": round(p2p, 3),
            "faults": r["faults"]}


def force_trial(rig_arg: str, overrides: list[str], q: float, F_ref: float) -> dict:
    r = _run(rig_arg, overrides, [f"q_dF_max={q}", f"schedule=[[0.0, 0.0, {F_ref}, {q}]]", f"duration_s={F_RUN_S}"],
             F_RUN_S, f"wf{q:g}-{F_ref:g}")
    t, F, u = r["t"], r["F"], r["u"]
    near = np.abs(F - F_ref) <= RESOLUTION_N
    reach = float(t[np.argmax(near)]) if near.any() else math.inf
    hold = (t >= F_HOLD_S[0]) & (t <= F_HOLD_S[1])
    rms = float(np.sqrt(np.mean((F[hold] - F_ref) ** 2))) if math.isfinite(reach) and not r["faults"] else math.inf
    return {"q_dF": q, "F_ref_N": F_ref, "reach_s": reach, "overshoot_N": round(float(F.max() - F_ref), 1),
            "hold_rms_err_N": round(rms, 3), "u_p2p_V": round(float(np.ptp(u[hold])), 3), "faults": r["faults"]}


def derive(rig_arg: str, overrides: list[str], progress=None) -> dict:
    say = progress or (lambda s: None)
    vel = []
    for q in Q_DV_DECADES:
        vel.append(velocity_trial(rig_arg, overrides, q))
        say(f"q_dV = {q:g}: {'stable' if vel[-1]['stable'] else 'unstable'}")
    stable = [v["q_dV"] for v in vel if v["stable"]]
    unstable = [v["q_dV"] for v in vel if not v["stable"] and (not stable or v["q_dV"] > max(stable))]
    if not stable:
        raise RuntimeError(f"no stable velocity weight among {Q_DV_DECADES}: {vel}")
    if unstable:
        lo, hi = max(stable), min(unstable)
        for i in (1, 2, 3):
            q = float(f"{lo * (hi / lo) ** (i / 4):.3g}")
            vel.append(velocity_trial(rig_arg, overrides, q))
            say(f"q_dV = {q:g}: {'stable' if vel[-1]['stable'] else 'unstable'}")
    vel.sort(key=lambda v: v["q_dV"])
    first_bad = min((v["q_dV"] for v in vel if not v["stable"]), default=math.inf)
    q_dV_max = max(v["q_dV"] for v in vel if v["stable"] and v["q_dV"] < first_bad)
    force = []
    for q in Q_DF_CANDIDATES:
        for F_ref in F_REFS_N:
            force.append(force_trial(rig_arg, overrides, q, F_ref))
            say(f"q_dF = {q:g}, F_ref = {F_ref:g} N: hold RMS {force[-1]['hold_rms_err_N']} N")
    scores = {q: float(np.mean([f["hold_rms_err_N"] for f in force if f["q_dF"] == q])) for q in Q_DF_CANDIDATES}
    q_dF_max = min(scores, key=lambda q: (scores[q], q))
    return {"version": WEIGHTS_VERSION, "rig": rig_arg, "overrides": list(overrides), "R": 1.0,
            "q_dV_max": q_dV_max, "q_dF_max": q_dF_max, "force_scores_rms_N": scores,
            "velocity_trials": vel, "force_trials": force,
            "procedure": {"V_step_mm_s": V_STEP_MM_S, "settle_s": SETTLE_S, "F_refs_N": list(F_REFS_N),
                          "hold_window_s": list(F_HOLD_S)}}


def artifact_path(rig_arg: str, overrides: list[str]) -> Path:
    key = json.dumps({"v": WEIGHTS_VERSION, "rig": rig_arg, "over": sorted(overrides),
                      "ctl": repr(NmpcControllerSettings()), "nmpc": repr(NmpcSettings()),
                      "dv": Q_DV_DECADES, "df": Q_DF_CANDIDATES}, sort_keys=True)
    return cache_dir() / f"weights-{hashlib.sha256(key.encode()).hexdigest()[:16]}.json"


@experiment
class BuildWeights(Experiment):
    """Paper III's NMPC weights by the paper's procedure, through the gateway (cached artifact)"""

    verb, name = "build", "weights"

    def add_arguments(self, p):
        add(p, rig("fef-virtual"))
        p.add_argument("--force", action="store_true", help="derive again even if the artifact exists")
        p.add_argument("--json", action="store_true")

    def main(self, args) -> int:
        path = artifact_path(args.rig, args.overrides)
        if path.is_file() and not args.force:
            res = json.loads(path.read_text())
            res["cached"] = True
        else:
            from tqdm import tqdm
            total = len(Q_DV_DECADES) + 3 + len(Q_DF_CANDIDATES) * len(F_REFS_N)
            with tqdm(total=total, desc="weights (one lockstep run each)", unit="run", file=sys.stderr) as bar:
                def say(text):
                    bar.set_postfix_str(text)
                    bar.update(1)
                res = derive(args.rig, args.overrides, say)
            artifacts.write_atomic(path, lambda tmp: tmp.write_text(json.dumps(res, indent=2, default=str)))
            res["cached"] = False
        res["path"] = str(path)
        if args.json:
            print(json.dumps(res, indent=2, default=str))
        else:
            print(f"q_dV_max = {res['q_dV_max']:g} 1/((mm/s)^2 s), q_dF_max = {res['q_dF_max']:g} 1/(N^2 s), R = 1 "
                  f"({'cached' if res['cached'] else 'derived'}: {path})")
            for v in res["velocity_trials"]:
                print(f"  q_dV {v['q_dV']:>8g}: {'stable  ' if v['stable'] else 'unstable'} velocity RMS error "
                      f"{v['velocity_rms_err_mm_s']} mm/s, u peak-to-peak {v['u_p2p_V']} V")
            for q, sc in res["force_scores_rms_N"].items():
                print(f"  q_dF {float(q):>8g}: mean hold RMS force error {sc:.2f} N over {', '.join(f'{f:g}' for f in F_REFS_N)} N")
        return 0
