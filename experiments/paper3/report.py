"""``hil report dashline`` and ``hil demo dashline``: Paper III's dash-line runs as figures.

``hil report dashline --out DIR`` runs, through the gateway in lockstep, the paper's five runs:
HMPC and HGTC on Gypsum and on Alumina 60 %, and the HGTC with its switching time raised to 1 s
on Alumina (Paper III Fig. 9-e), and writes into ``DIR``:

- ``signals_<run>.png`` (Fig. 9): per run, the force against the reference the controller aimed
  at, the ram velocity (estimate and reference), the mode (HMPC: the supervisor's emphasis; HGTC:
  force or velocity control) with the extrude bit, and the command voltage;
- ``thickness.png`` (Fig. 10-11): the line's width along each dash, every run, from the rig's line
  sensor, with the dash's window and the 0.6-0.75 mm band;
- ``report.md`` (the table of every figure) and ``results.json`` (every metric); the records
  (``<run>.h5``) stay beside them.

``hil demo dashline`` is one Gypsum HMPC run and its picture (``make demo``), with the quick
explicit MPC (``--points-per-axis 3 --validation-points 200 --train-scale 0.2``, ~25 s to build,
the suite's; the full one takes 8-15 min here and is what the report uses).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from hiltools.records import load

from .run import TRIM_MM, DashSpec, run
from ..registry import Experiment, experiment

RUNS = {
    "hmpc-gypsum": ("gypsum-run", "hmpc", ()),
    "hgtc-gypsum": ("gypsum-run", "hgtc", ()),
    "hmpc-alumina": ("alumina60-run", "hmpc", ()),
    "hgtc-alumina": ("alumina60-run", "hgtc", ()),
    "hgtc-alumina-1s": ("alumina60-run", "hgtc", ("switch_s=1.0",)),
}
TITLES = {"hmpc-gypsum": "a) Gypsum, HMPC", "hgtc-gypsum": "b) Gypsum, HGTC (tuned on Gypsum)",
          "hmpc-alumina": "c) Alumina 60 %, HMPC", "hgtc-alumina": "d) Alumina 60 %, HGTC tuned on Gypsum",
          "hgtc-alumina-1s": "e) Alumina 60 %, HGTC, switching time 1 s"}
BAND_MM = (0.6, 0.75)
#: The quick explicit MPC the demo and the suite use.
QUICK_EMPC = ("empc_points_per_axis=3", "empc_validation_points=200", "empc_train_scale=0.2")


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_all(out: Path, names=tuple(RUNS), sets: tuple = (), progress=_progress) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    res = {}
    for n in names:
        paste, ctl, extra = RUNS[n]
        progress(f"{n}: {ctl} on {paste} {' '.join(extra)}")
        res[n] = run(DashSpec(paste, ctl, sets=tuple(extra) + tuple(sets), record=str(out / f"{n}.h5")))
    return res


def _signals_figure(name: str, m: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = load(m["record"])
    t = r["t_s"]
    sig = {n: r["signals"][:, i] for i, n in enumerate(r["signal_names"])}
    tr = {n: r["trace"][:, i] for i, n in enumerate(r["trace_names"])}
    fig, ax = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    ax[0].plot(t, sig["force_N"], lw=0.8, label="force (load cell)")
    ax[0].plot(t, tr["F_ref_N"], lw=1, ls="--", label="F_ref (controller)")
    ax[0].set_ylabel("N")
    ax[1].plot(t, tr["V_r_est_mm_s"], lw=0.6, label="ram velocity (controller's estimate)")
    ax[1].plot(t, tr["V_ref_mm_s"], lw=1, ls="--", label="V_ref (PMAC)")
    ax[1].set_ylabel("mm/s")
    ax[1].set_ylim(-0.5, 1.0)
    mode = "emphasis: force (1) / velocity (0)" if m["controller"] == "hmpc" else "force control (1) / velocity (0)"
    ax[2].step(t, tr["force_mode"], where="post", lw=1, label=mode)
    ax[2].step(t, sig["pmac_extrude"] * 0.5 + 1.5, where="post", lw=1, label="extrude bit (PMAC), raised")
    ax[2].set_yticks([0, 1, 1.5, 2])
    ax[2].set_yticklabels(["low", "high", "off", "on"])
    ax[3].plot(t, r["applied"][:, 0], lw=0.6, label="command (applied)")
    ax[3].set_ylabel("V")
    ax[3].set_xlabel("t (s)")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=8)
    s = m["summary"]
    fig.suptitle(f"{TITLES.get(name, name)}: overshoot {s['force_overshoot_N']} N, to force {s['time_to_force_s']} s, "
                 f"thickness {s['thickness_mm']['mean_min']}-{s['thickness_mm']['mean_max']} mm", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _thickness_figure(results: dict, path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.3 * n), sharex=True, squeeze=False)
    for ax, (name, m) in zip(axes[:, 0], results.items()):
        r = load(m["record"])
        sig = {k: r["signals"][:, i] for i, k in enumerate(r["signal_names"])}
        valid = sig["line_valid"] > 0.5
        for d in m["dashes"]:
            seen = valid & (sig["line_dash"] == (d["dash"] & 7)) & (r["t_s"] >= d["t_on_s"])
            if not seen.any():
                continue
            rel = sig["line_s_mm"][seen]
            order = np.argsort(rel, kind="stable")
            ax.plot(rel[order], sig["line_width_mm"][seen][order], lw=1, label=f"dash {d['dash']}")
        length = m["dash_length_mm"]
        ax.axvspan(TRIM_MM, length - TRIM_MM, color="0.9", zorder=0, label="window")
        ax.axhspan(*BAND_MM, color="green", alpha=0.08, zorder=0, label="0.6-0.75 mm")
        ax.set_ylabel("width (mm)")
        ax.set_ylim(0, 1.0)
        ax.set_title(TITLES.get(name, name), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower center", fontsize=7, ncol=6)
    axes[-1, 0].set_xlabel("position along the dash (mm), from the line sensor")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(results: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = [_signals_figure(n, m, out / f"signals_{n}.png") for n, m in results.items()]
    files.append(_thickness_figure(results, out / "thickness.png"))
    lines = ["# Paper III dash lines through the gateway (lockstep)", "",
             "Thickness from the rig's line sensor over each dash's window (2 mm from each end); "
             "figures from the records beside this file.", "",
             "| run | dash | thickness mean (min-max), mm | overshoot, N | to force, s | start, s | stop, s | bubble recovery, s |",
             "|---|---|---|---|---|---|---|---|"]
    for n, m in results.items():
        for d in m["dashes"]:
            th = d.get("thickness_mm", {})
            lines.append(f"| {TITLES.get(n, n)} | {d['dash']} | {th.get('mean')} ({th.get('min')}-{th.get('max')}) | "
                         f"{d['force_overshoot_N']} | {d['time_to_force_s']} | {d.get('start_delay_s')} | "
                         f"{d['stop_delay_s']} | {d.get('bubble_recovery_s', '')} |")
    lines += ["", "| run | thickness spread (max - min over the dashes), mm | worst overshoot, N | faults |", "|---|---|---|---|"]
    for n, m in results.items():
        s = m["summary"]
        lines.append(f"| {TITLES.get(n, n)} | {s['thickness_mm']['spread']} | {s['force_overshoot_N']} | {m['faults'] or 'none'} |")
    lines += ["", *[f"![{p.stem}]({p.name})" for p in files], ""]
    (out / "report.md").write_text("\n".join(lines))
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    return [*files, out / "report.md", out / "results.json"]


@experiment
class ReportDashline(Experiment):
    """Paper III's dash-line runs (HMPC and HGTC, Gypsum and Alumina) through the gateway, as figures"""

    verb, name = "report", "dashline"

    def add_arguments(self, p):
        p.add_argument("--out", default="out/dashline")
        p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                       help="a rig value or controller setting for every run")

    def main(self, args) -> int:
        out = Path(args.out)
        res = run_all(out, sets=tuple(args.sets))
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0


@experiment
class DemoDashline(Experiment):
    """One Gypsum dash-line run with the HMPC and its picture (a first look at Paper III)"""

    verb, name = "demo", "dashline"

    def add_arguments(self, p):
        p.add_argument("--out", default="out/demo")

    def main(self, args) -> int:
        out = Path(args.out)
        res = run_all(out / "dashline", names=("hmpc-gypsum",), sets=QUICK_EMPC)
        m = res["hmpc-gypsum"]
        for d in m["dashes"]:
            print(f"dash {d['dash']}: thickness {d['thickness_mm']['mean']} mm, overshoot {d['force_overshoot_N']} N, "
                  f"force reached in {d['time_to_force_s']} s")
        for f in write_report(res, out / "dashline"):
            print(f"wrote {f}")
        return 0
