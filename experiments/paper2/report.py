"""Paper II's report: ``hil report milling`` (every case at its corner phases, Fig. 4, 7 and 8 and
the tables of the paper, from the records)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from controllers.milling import MillingSettings, check_force_cap
from controllers.trajectories import diamond, interpolate
from gateway.config import load_rig
from hiltools.records import load

from ..cluster import fan_out
from ..cnc import voltage_law_argument
from ..registry import Experiment, experiment
from .forces import lateral_force, per_rev_max, rev_samples
from .run import (
    CORNER_WINDOW_S,
    DEC_CASES,
    HIER_CASES,
    MillingSpec,
    case_spec,
    corner_phase_sizes,
    emphasis,
    force_cap_argument,
    phase_summary,
    run,
    weights_unit_argument,
)

# ------------------------------------------------------------------------------ the report
FIG4_CASES = ("I", "III", "V", "VI", "IX")
FIG7_CASES = ("X", "XIV", "XVIII", "XIX")


def run_cases(out: Path, cases=(*HIER_CASES, *DEC_CASES), model: str | None = None, workers: int = 2,
              progress: bool = True, weights_unit: str = "mm", overrides: tuple = (), corner_phases: int = 1,
              force_cap_N: float = 0.0, voltage_law: str = "paper") -> dict:
    """Every case, ``workers`` at a time (each its own three processes on a private bus; lockstep,
    so the figures do not depend on it); the records are kept in ``out``. ``overrides``: the
    rig's ``--set KEY=VALUE`` for every run (e.g. a finer encoder: docs/paper2.md).
    ``corner_phases`` N > 1: each case N times, its right corner moved over one tooth period
    (:func:`corner_phase_sizes`); the case's figures are the first run's (the diamond as given),
    and ``corner_phases`` lists every run's (only the first run's record is kept)."""
    out.mkdir(parents=True, exist_ok=True)
    cases = list(cases)
    kw = dict(weights_unit=weights_unit, overrides=tuple(overrides), force_cap_N=force_cap_N, voltage_law=voltage_law)
    sizes, span = corner_phase_sizes(case_spec(cases[0], model, **kw), corner_phases) if corner_phases > 1 else ([None], 0.0)
    jobs = [(c, j) for c in cases for j in range(len(sizes))]

    def one(job):
        c, j = job
        extra = {} if sizes[j] is None else {"size_mm": sizes[j]}
        return run(case_spec(c, model, record=str(out / f"case_{c}.h5") if j == 0 else None, **kw, **extra))
    ms = fan_out(one, jobs, workers, "Paper II cases", progress)
    res = {}
    for (c, j), m in zip(jobs, ms):
        if j == 0:
            res[c] = m
        if len(sizes) > 1:
            res[c].setdefault("corner_phases", []).append(phase_summary(m, j * span / len(sizes)))
    return res


def phase_values(m: dict, key: str) -> list[float]:
    """A case's ``key`` (a :func:`phase_summary` name) over its corner phases: an axis error over
    the runs the interlock did not stop (after a stop the axes stand and the reference goes on),
    the force over all of them."""
    return [p[key] for p in m.get("corner_phases") or () if not (key.endswith("_um") and p["faults"])]


def phase_range(m: dict, key: str) -> str:
    """``value`` of the case, with ``[min-max]`` over its corner phases where it has them."""
    v = {"right_force_error_N": m["corners"]["right"]["force_error_N"], "max_force_N": m["max_force_N"],
         "right_ex_um": m["corners"]["right"]["ex"]}[key]
    vals = phase_values(m, key)
    return f"{v} [{min(vals):.1f}-{max(vals):.1f}]" if vals else f"{v}"


def write_report(results: dict, out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")

    files = []
    any_m = next(iter(results.values()))
    ref = interpolate(diamond(any_m["size_mm"], any_m["reference_feed_mm_s"]))
    for fname, group, title in (("right_corner_hierarchical.png", FIG4_CASES, "hierarchical (Fig. 4)"),
                                ("right_corner_decentralized.png", FIG7_CASES, "decentralized (Fig. 7)")):
        p = _right_corner_figure(results, group, title, ref, any_m["force_ref_N"], out / fname)
        if p is not None:
            files.append(p)
    files.append(_fig8_figure(results, out / "fig8_max_errors.png"))
    lines = _report_head(any_m)
    for title, group in (("Table 1: hierarchical (emphasis q/q_b)", HIER_CASES), ("Table 2: decentralized, q = 0 (emphasis 1/q_b)", DEC_CASES)):
        cs = [c for c in group if c in results]
        if cs:
            lines += _case_table(title, cs, results)
    lines += ["Figures: " + ", ".join(f"[{f.name}]({f.name})" for f in files)]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return files + [md]


def _right_corner_figure(results: dict, group, title: str, ref, F_ref: float, p: Path) -> Path | None:
    """Fig. 4 / Fig. 7 at ``p``: the right-corner transients (x-y, e_x, e_y in um, force error in N) of
    ``group``'s cases that ran; None if none did."""
    import matplotlib.pyplot as plt
    kc = ref.corner_k["right"]
    cs = [c for c in group if c in results]
    if not cs:
        return None
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.6))
    for c in cs:
        r = load(results[c]["record"])
        x, y = r["signals"][:, 0], r["signals"][:, 2]
        k = r["k"] - r["k"][0]
        w = (k >= kc - 30) & (k <= kc + 400)
        lab = f"{c} ({'q/q_b' if c in HIER_CASES else '1/q_b'} = {emphasis(c):g})" + (" tripped" if results[c]["faults"] else "")
        F = per_rev_max(lateral_force(r), rev_samples(results[c]["spindle_rpm"], ref.T))
        axes[0].plot((x[w] - ref.x[kc]) * 1e3, (y[w] - ref.y[kc]) * 1e3, lw=1, label=lab)
        axes[1].plot(k[w] - kc, (ref.x[k[w]] - x[w]) * 1e3, lw=1, label=lab)
        axes[2].plot(k[w] - kc, (ref.y[k[w]] - y[w]) * 1e3, lw=1, label=lab)
        axes[3].plot(k[w] - kc, F[w] - F_ref, lw=1, label=lab)
    kk = np.arange(kc - 300, min(len(ref.x), kc + 300))
    axes[0].plot((ref.x[kk] - ref.x[kc]) * 1e3, (ref.y[kk] - ref.y[kc]) * 1e3, "k--", lw=1, label="path")
    axes[0].set_xlim(-150, 60)
    axes[0].set_ylim(-120, 120)
    for a, t in zip(axes, ("x-y near the right corner (um)", "e_x (um) vs samples after the corner",
                           "e_y (um)", f"force error: per-revolution max - {F_ref:g} N")):
        a.set_title(f"{title}: {t}", fontsize=9)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _fig8_figure(results: dict, p: Path) -> Path:
    """Fig. 8 at ``p``: the maximum right-corner errors (um, N) against the emphasis, both controllers."""
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.4))
    for group, label, mk in ((HIER_CASES, "hierarchical (q/q_b)", "o-"), (DEC_CASES, "decentralized (1/q_b)", "s--")):
        cs = [c for c in group if c in results]
        if cs:
            _fig8_group(axes, results, cs, group, label, mk)
    for a, t in zip(axes, ("max e_x (um)", "max e_y (um)", "max contour error (um)", "max force error (N)")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("emphasis on force: q/q_b or 1/q_b")
        a.set_title(f"right corner: {t} (Fig. 8)", fontsize=9)
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(p, dpi=100)
    plt.close(fig)
    return p


def _fig8_group(axes, results: dict, cs: list[str], group: dict, label: str, mk: str) -> None:
    """One controller's cases ``cs`` on Fig. 8's four panels: the maxima, their spread over the corner phases, the trips."""
    xs = [emphasis(c) for c in cs]
    for a, key in zip(axes, ("ex", "ey", "contour", "force_error_N")):
        a.plot(xs, [results[c]["corners"]["right"][key] for c in cs], mk, label=label)
        pkey = {"ex": "right_ex_um", "force_error_N": "right_force_error_N"}.get(key)
        if pkey and all(results[c].get("corner_phases") for c in cs):       # the spread over the corner's phase
            vals = [phase_values(results[c], pkey) or [results[c]["corners"]["right"][key]] for c in cs]
            lo, hi = [min(v) for v in vals], [max(v) for v in vals]
            a.fill_between(xs, lo, hi, alpha=0.15, color=a.lines[-1].get_color(),
                           label=f"{label.split()[0]}: range over {len(results[cs[0]]['corner_phases'])} corner phases")
        tripped = [(e, results[c]["corners"]["right"][key]) for c, e in zip(cs, xs) if results[c]["faults"]]
        if tripped:
            a.plot(*zip(*tripped), "rx", ms=10, label="tool-breakage interlock tripped" if group is DEC_CASES else None)


def _report_head(any_m: dict) -> list[str]:
    """``report.md``'s title and the paragraphs on how the cases ran (the cut, the weights, the corner phases)."""
    F_ref = any_m["force_ref_N"]
    lines = ["# Paper II through the gateway: hierarchical force-position control of micro end milling", "",
             f"Diamond {any_m['size_mm']:g} mm, F_ref {F_ref:g} N -> feed {any_m['reference_feed_mm_s']:.4f} mm/s at "
             f"{any_m['spindle_rpm']:g} rpm, {any_m['depth_mm']:g} mm (force model {any_m['model']}); lockstep, three processes, "
             f"R_b = {any_m['r_b']:g} I2, the weights for axis errors in {any_m.get('weights_unit', 'mm')}"
             f"{' (--weights-unit um: docs/paper2.md)' if any_m.get('weights_unit') == 'um' else ''}"
             f"{'; the force cap at ' + format(any_m['force_cap_N'], 'g') + ' N (--force-cap)' if any_m.get('force_cap_N') else ''}"
             f"{'; the smooth voltage law (--voltage-law smooth: docs/paper1.md)' if any_m.get('voltage_law') == 'smooth' else ''}. "
             f"Right-corner maxima over {CORNER_WINDOW_S:g} s after the corner; the force is the "
             "dynamometer's largest lateral force over each revolution. Steady figures of a tripped run are after the stop.", ""]
    nph = len(any_m.get("corner_phases") or ())
    if nph:
        lines += [f"Each case was also run with its right corner moved over one tooth period in {nph} steps "
                  f"(--corner-phases {nph}: diamond sizes {any_m['corner_phases'][0]['size_mm']:g}-"
                  f"{any_m['corner_phases'][-1]['size_mm']:.5f} mm); [min-max] over those runs beside the "
                  "first run's figure, and the faults column counts the runs that tripped.", ""]
    return lines


def _case_table(title: str, cs: list[str], results: dict) -> list[str]:
    """Table 1 or 2 as Markdown lines: a row per case of ``cs`` with the figures measured here (um, N)."""
    head = ("| case | q | q_b | emphasis | right ex (um) | right ey (um) | right contour (um) | right force error (N) | "
            "steady ex (um) | steady ey (um) | steady force error (N) | max force (N) | steady step RMS (V) | "
            "reversing steps | faults |")
    rule = "|" + "---|" * 15
    lines = [f"## {title}", "", head, rule]
    for c in cs:
        m = results[c]
        rc, s = m["corners"]["right"], m["steady_rms"]
        faults = ", ".join(m["faults"]) or "none"
        if m.get("corner_phases"):
            trips = sum(bool(p["faults"]) for p in m["corner_phases"])
            faults = f"{faults}; {trips}/{len(m['corner_phases'])} phases tripped"
        w = m.get("smoothness_steady_worst") or {}
        lines.append(f"| {c} | {m['q']:g} | {m['q_b']:g} | {emphasis(c):g} | {phase_range(m, 'right_ex_um')} | {rc['ey']} | "
                     f"{rc['contour']} | {phase_range(m, 'right_force_error_N')} | {s['ex_um']} | {s['ey_um']} | "
                     f"{s['force_error_N']} | {phase_range(m, 'max_force_N')} | {w.get('step_rms_V')} | "
                     f"{w.get('reversing_steps')} | {faults} |")
    lines.append("")
    return lines


@experiment
class ReportMilling(Experiment):
    """Paper II's cases I-XIX through the gateway: Fig. 4, 7 and 8 equivalents, Tables 1-2 (PNG + Markdown)"""

    verb, name = "report", "milling"

    def add_arguments(self, p):
        p.add_argument("--out", default="out/report-milling")
        p.add_argument("--cases", default=None, metavar="I,II,...", help="a subset of I-XIX (default all)")
        p.add_argument("--model", default=None, help="force model (.json or a rig name; default cnc-milling-virtual's)")
        p.add_argument("--workers", type=int, default=2, help="runs at a time (default 2)")
        p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="a rig setting for every run (cnc-milling-virtual's), e.g. drivers.x.resolution_mm=1.075e-6")
        p.add_argument("--corner-phases", type=int, default=1, metavar="N",
                       help="run each case N times, its right corner moved over one tooth period (default 1: once)")
        weights_unit_argument(p)
        force_cap_argument(p)
        voltage_law_argument(p, "(36)")

    def main(self, args) -> int:
        cases = tuple(c.strip() for c in args.cases.split(",")) if args.cases else (*HIER_CASES, *DEC_CASES)
        bad = [c for c in cases if c not in HIER_CASES and c not in DEC_CASES]
        if bad:
            print(f"hil report milling: error: case {bad[0]!r}; allowed: {', '.join([*HIER_CASES, *DEC_CASES])}", file=sys.stderr)
            return 2
        out = Path(args.out)
        check_force_cap(MillingSettings(force_cap_N=args.force_cap))     # at the cases' 30 N, before any run starts
        if args.overrides:          # a bad key or value is refused before any run starts
            load_rig(MillingSpec.rig, list(args.overrides))
        if not 1 <= args.corner_phases <= 64:
            print(f"hil report milling: error: --corner-phases {args.corner_phases}: allowed 1-64", file=sys.stderr)
            return 2
        res = run_cases(out, cases, args.model, args.workers, weights_unit=args.weights_unit, overrides=tuple(args.overrides),
                        force_cap_N=args.force_cap, voltage_law=args.voltage_law,
                        corner_phases=args.corner_phases)
        for f in write_report(res, out):
            print(f"wrote {f}")
        return 0
