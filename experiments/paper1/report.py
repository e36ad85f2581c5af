"""``hil report contour``: Paper I's cases I-X (and the baselines) through the gateway, as figures.

Writes, into ``--out`` (default ``out/report``):

- ``corners_diamond.png``: right- and top-corner transients of cases I-V (path near the corner,
  e_x and e_y against time), as Paper I's Fig. 6-7, and the voltage the DAC held on the axis that
  reverses there (at the right corner, case V's eq. (25) puts +10 V on x for a sample: the
  feedforward's brake, see docs/paper1.md);
- ``max_transient.png``: the maximum transient axial and contour errors per case, diamond and
  freeform, as Fig. 4 and 11 (true distance and Paper I's estimate side by side);
- ``steady_state.png``: the steady-state RMS errors per case against two encoder resolutions,
  as Fig. 8 and 12;
- ``report.md``: the table of every figure, and ``results.json``: every metric.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from controllers.trajectories import diamond, interpolate
from hiltools.records import load

from .run import CASES, DIAMOND_CASES, FREEFORM_CASES, RunSpec, run
from ..registry import Experiment, experiment

ENCODER_UM = 0.1075


def run_cases(out: Path, cases=tuple(CASES), baselines: bool = True, progress=print, **kw) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for c in cases:
        q, qb = CASES[c]
        contour = "diamond" if c in DIAMOND_CASES else "freeform"
        progress(f"case {c}: {contour}, q = {q:g}, q_b = {qb:g}")
        results[c] = run(RunSpec(contour=contour, q=q, q_b=qb, record=str(out / f"case_{c}.h5"), **kw))
    if baselines:
        for contour in ("diamond", "freeform"):
            progress(f"decentralized (q = 0, q_b = 0.1), {contour}")
            results[f"decentralized-{contour}"] = run(RunSpec(contour=contour, controller="decentralized", q=0.0, q_b=0.1,
                                                             record=str(out / f"decentralized_{contour}.h5"), **kw))
            progress(f"cross-coupled (Koren), {contour}")
            results[f"ccc-{contour}"] = run(RunSpec(contour=contour, controller="ccc", record=str(out / f"ccc_{contour}.h5"), **kw))
    return results


def write_report(results: dict, out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")

    files = []
    dia = [c for c in DIAMOND_CASES if c in results]
    if dia:
        files.append(_corners_figure(results, dia, out))
    for what, fname, title in (("max_transient_um", "max_transient.png", "maximum transient error (um)"),
                               ("steady_rms_um", "steady_state.png", "steady-state RMS error (um)")):
        p = _errors_figure(results, what, fname, title, out)
        if p is not None:
            files.append(p)
    md = out / "report.md"
    md.write_text("\n".join(_table_lines(results, files)) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return files + [md]


def _corners_figure(results: dict, dia: list[str], out: Path) -> Path:
    """``corners_diamond.png``: the right- and top-corner transients of the diamond cases ``dia`` (Fig. 6-7)."""
    import matplotlib.pyplot as plt
    ref = interpolate(diamond(results[dia[0]]["size_mm"], results[dia[0]]["speed_mm_s"]))
    fig, axes = plt.subplots(2, 4, figsize=(19, 8))
    for row, corner in enumerate(("right", "top")):
        _corner_row(axes[row], ref, corner, results, dia)
    fig.tight_layout()
    p = out / "corners_diamond.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _corner_row(axes, ref, corner: str, results: dict, dia: list[str]) -> None:
    """One corner's four panels: x-y near it, e_x and e_y (um) and the reversing axis' applied volts, per sample after it."""
    kc = ref.corner_k[corner]
    for c in dia:
        r = load(results[c]["record"])
        x, y = r["signals"][:, 0], r["signals"][:, 2]
        k = r["k"] - r["k"][0]
        w = (k >= kc - 30) & (k <= kc + 150)
        lab = f"{c} (q/q_b = {CASES[c][0] / CASES[c][1]:g})"
        axes[0].plot((x[w] - ref.x[kc]) * 1e3, (y[w] - ref.y[kc]) * 1e3, lw=1, label=lab)
        axes[1].plot((k[w] - kc), (ref.x[k[w]] - x[w]) * 1e3, lw=1, label=lab)
        axes[2].plot((k[w] - kc), (ref.y[k[w]] - y[w]) * 1e3, lw=1, label=lab)
        axis = 0 if corner == "right" else 1          # the axis that reverses at this corner
        axes[3].step((k[w] - kc), r["applied"][w, axis], where="post", lw=1, label=lab)
    kk = np.arange(kc - 60, kc + 60)
    axes[0].plot((ref.x[kk] - ref.x[kc]) * 1e3, (ref.y[kk] - ref.y[kc]) * 1e3, "k--", lw=1, label="path")
    axes[0].set_xlim(-60, 30)
    axes[0].set_ylim(-45, 45)
    axes[0].set_title(f"{corner} corner: x-y near the corner (um)")
    axes[1].set_title(f"{corner} corner: e_x (um) vs samples after it")
    axes[2].set_title(f"{corner} corner: e_y (um)")
    axes[3].set_title(f"{corner} corner: applied u_{'x' if corner == 'right' else 'y'} (V)")
    axes[3].set_xlim(-5, 40)
    for a in axes:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)                  # every panel: the cases are told apart in each


def _errors_figure(results: dict, what: str, fname: str, title: str, out: Path) -> Path | None:
    """``fname``: the ``what`` errors (um) per case as bars, a panel per path that ran (Fig. 4, 8, 11, 12); None if none ran."""
    import matplotlib.pyplot as plt
    groups = [(g, label) for g, label in ((DIAMOND_CASES, "diamond"), (FREEFORM_CASES, "freeform"))
              if any(c in results for c in g)]           # a panel per path that ran (no empty axes)
    if not groups:
        return None
    fig, axes = plt.subplots(1, len(groups), figsize=(7 * len(groups), 4.5), squeeze=False)
    for ax, (group, label) in zip(axes[0], groups):
        cs = [c for c in group if c in results]
        keys = ("ex", "ey", "contour", "contour_estimate")
        xs = np.arange(len(cs))
        for i, key in enumerate(keys):
            ax.bar(xs + (i - 1.5) * 0.2, [results[c][what][key] for c in cs], 0.2, label=key)
        if what == "steady_rms_um":
            ax.axhline(2 * ENCODER_UM, color="k", ls="--", lw=1, label="two encoder resolutions")
            ax.set_ylim(0, 2 * ENCODER_UM * 1.6)
        else:
            ax.set_yscale("log")
            lo, hi = ax.get_ylim()
            ax.set_ylim(lo, hi * 4)              # room for the legend above the bars
        ax.set_xticks(xs, [f"{c}\nq/q_b={CASES[c][0] / CASES[c][1]:g}" for c in cs])
        ax.set_title(f"{label}: {title}")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8, loc="upper center", ncol=3)
    fig.tight_layout()
    p = out / fname
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _table_lines(results: dict, files: list[Path]) -> list[str]:
    """``report.md``'s lines: the table of every run's figures (um) and the links to ``files``."""
    lines = ["# Paper I through the gateway: hierarchical optimal contour control", "",
             "Lockstep, friction on, controller, gateway and virtual CNC as separate processes. Errors in um.",
             "`contour` is the true shortest distance to the path; `estimate` is Paper I's eq. (26)/(27).", "",
             "| run | q | q_b | max ex | max ey | max contour | max estimate | right-corner contour | right-corner estimate | steady ex | steady ey | steady contour | saturated |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in results.items():
        rc = m["corners"].get("right", {})
        lines.append(f"| {name} ({m['controller']}, {m['contour']}) | {m['q'] if m['q'] is not None else '-'} | "
                     f"{m['q_b'] if m['q_b'] is not None else '-'} | {m['max_transient_um']['ex']} | {m['max_transient_um']['ey']} | "
                     f"{m['max_transient_um']['contour']} | {m['max_transient_um']['contour_estimate']} | {rc.get('contour', '-')} | "
                     f"{rc.get('contour_estimate', '-')} | {m['steady_rms_um']['ex']} | {m['steady_rms_um']['ey']} | "
                     f"{m['steady_rms_um']['contour']} | {m['saturated_fraction']:.3f} |")
    lines += ["", "Figures: " + ", ".join(f"[{f.name}]({f.name})" for f in files)]
    return lines


def _progress(text: str) -> None:
    import sys
    print(text, file=sys.stderr, flush=True)


@experiment
class ReportContour(Experiment):
    """Paper I's cases I-X and the baselines through the gateway, as figures"""

    verb, name = "report", "contour"

    def add_arguments(self, p):
        p.add_argument("--out", default="out/report")
        p.add_argument("--no-baselines", action="store_true")

    def main(self, args) -> int:
        out = Path(args.out)
        res = run_cases(out, baselines=not args.no_baselines, progress=_progress)
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0


@experiment
class DemoContour(Experiment):
    """Cases I and V side by side (a first look at Paper I)"""

    verb, name = "demo", "contour"

    def add_arguments(self, p):
        p.add_argument("--out", default="out/demo")

    def main(self, args) -> int:
        out = Path(args.out)
        res = run_cases(out, cases=("I", "V"), baselines=False, progress=_progress)
        a, b = res["I"], res["V"]
        print(f"{'diamond, 8 mm/s, hierarchical':36s} {'case I (q/q_b=0.01)':>20s} {'case V (q/q_b=100)':>20s}")
        rows = [("max transient e_x (um)", ("max_transient_um", "ex")), ("max transient e_y (um)", ("max_transient_um", "ey")),
                ("max transient contour (um)", ("max_transient_um", "contour")),
                ("right corner contour (um)", ("corners", "right", "contour")),
                ("right corner estimate eq.26 (um)", ("corners", "right", "contour_estimate")),
                ("steady RMS contour (um)", ("steady_rms_um", "contour")), ("saturated fraction", ("saturated_fraction",))]
        for label, keys in rows:
            va, vb = a, b
            for kk in keys:
                va, vb = va[kk], vb[kk]
            print(f"{label:36s} {va:>20} {vb:>20}")
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0
