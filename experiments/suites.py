"""The HIL regression suites: each paper's cases, the figures taken from each run, the golden file
they are compared with and its tolerances. One definition, used by ``hil regress`` and by the
pytest HIL tests (``tests/hil/test_paper*.py``), so the two cannot drift apart.

A suite is a :class:`Suite` registered in :data:`SUITES`:

- ``cases``: the case names, in order; ``run_case(case, ctx)`` runs one through the gateway and
  returns its metrics (what ``hil run ...`` prints as JSON);
- ``applicable(rig)``: None, or why the suite cannot run on that rig (it is then skipped, not
  failed: Paper II needs a dynamometer and the cut, Paper III the FEF's ram and PMAC);
- ``prepare(ctx)``: what every case needs first, once (Paper II's identified force model, Paper
  III's explicit MPC); its result is handed to every case in ``ctx.prepared``;
- ``figures(metrics)``: figure name -> value; ``judged(figure, metrics)``: False where a figure is
  not a controller's (the steady state of a run the interlock stopped); ``floor(figure, value)``:
  what a figure that does not move with the rounding may move (and why); ``default_tolerance``:
  a one-run golden file's rule;
- ``golden``: the file of figures (``experiments/golden/<suite>.json``): per case and figure its
  value, its tolerance and why that tolerance (``{"cases": {case: {figure: {"value", "tolerance",
  "why"}}}, "derived": ...}``). The package's files are derived from measured spread (``hil build
  golden``, :mod:`experiments.derive_golden`): the suites run under several numeric configurations (other
  BLAS, SIMD and libm kernels: another CPU's rounding), each figure's golden value the median over
  them, its tolerance from how far it moved there and, for Paper II's statistics over corner
  phases, from how far the phases spread. A lab keeps its own with ``hil regress --write-golden
  DIR`` (one run: the suite's default rule, :meth:`Suite.default_tolerance`) and compares with it
  with ``--golden DIR``; a bare number in a golden file is judged by the default rule too.
"""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from controllers import contour
from drivers.machines import MACHINES
from hilconf import Registry
from hiltools import launch
from hiltools.identify import identify_cnc
from hiltools.launch import is_virtual

from .paper1 import run as paper1
from .paper2 import identify as paper2_identify
from .paper2 import run as paper2
from .paper3 import run as paper3
from .cluster import fan_out
from .gaintables import ensure_milling_gains

SUITES = Registry("regression suite")
GOLDEN_DIR = Path(__file__).with_name("golden")


@dataclass
class Context:
    """What one case is run with: the rig (name or file), its ``--set`` values, the mode, where its
    record goes, and the suite's prepared artifacts."""

    rig: str
    overrides: tuple = ()
    mode: str = "lockstep"
    record: str | None = None
    prepared: dict = field(default_factory=dict)
    workdir: str = "."


@dataclass(frozen=True)
class Golden:
    """One figure's golden value, its allowed difference (None: not judged) and why that much."""

    value: float | None
    tolerance: float | None
    why: str = ""


@dataclass(frozen=True)
class Figure:
    """One figure of one case against its golden value. ``ok`` is None when it is not judged."""

    name: str
    value: float | None
    golden: float | None
    tolerance: float | None
    ok: bool | None

    def describe(self) -> str:
        if self.golden is None and self.value is not None:
            return f"{self.name}: {self.value} has no golden value"
        if self.ok is False and (self.value is None or self.golden is None):
            return f"{self.name}: {self.value} != golden {self.golden}"
        return f"{self.name}: {self.value} vs golden {self.golden} (tolerance {self.tolerance:.3g})"


class Suite:
    name = ""
    title = ""
    default_rig = ""
    cases: tuple[str, ...] = ()

    def applicable(self, rig) -> str | None:
        return None

    def prepare(self, ctx: Context, progress: bool = False) -> dict:
        return {}

    def run_case(self, case: str, ctx: Context) -> dict:      # pragma: no cover - abstract
        raise NotImplementedError

    def figures(self, m: dict) -> dict:                        # pragma: no cover - abstract
        raise NotImplementedError

    def standard_errors(self, m: dict) -> dict:
        """Figure -> the standard error of a figure that is a statistic over a family of runs
        (Paper II's medians over corner phases); none for a figure of one run."""
        return {}

    def judged(self, key: str, m: dict) -> bool:
        """Whether ``key`` of the run ``m`` is a controller's figure (not: the steady state of a
        run the interlock stopped)."""
        return True

    def default_tolerance(self, case: str, key: str, value: float) -> tuple[float, str]:  # pragma: no cover
        """The tolerance of a figure with no measured spread (a lab's one-run golden file), and why."""
        raise NotImplementedError

    #: a phase statistic's tolerance in its standard errors. A machine whose rounding re-draws the
    #: chaotic runs gives another sample of the family: its median differs from the golden one (the
    #: median over the draws, only some of them independent re-draws) by 1 to 1.4 SE as one standard
    #: deviation, and the SE is itself estimated from at most 8 phases (a t-like tail, ~7 degrees of
    #: freedom). At 4.5 SE a false alarm per figure is ~5e-4 to 3e-3 (Monte Carlo under those
    #: assumptions): 1.5-9 % over Paper II's ~30 figures the SE governs, on a new CPU; twice the range
    #: over two real CPUs' draws, kept side by side, governs the rest. One SE (the first rule) failed
    #: on a second CPU (an AMD EPYC with AVX-512: case VII's right-corner ex median 1.8 SE off, 62.4 um
    #: against 56.9 +- 3.1).
    SE_MULTIPLE = 4.5

    def derive_tolerance(self, key: str, value: float, config_range: float, se: float | None) -> tuple[float, str]:
        """A golden figure's tolerance from its measured spread: ``config_range`` (max - min over the
        draws), ``se`` (a phase statistic's standard error, else None). At least twice the range (a
        few draws understate the spread of all machines), :attr:`SE_MULTIPLE` standard errors of a
        phase median (the family's own sampling spread: a machine whose rounding re-draws the
        chaotic runs moves the median by about one), and the figure's floor (:meth:`floor`: what a
        deterministic figure may move, and the change it must still catch)."""
        floor, floor_why = self.floor(key, value)
        parts = [(2.0 * config_range, f"2 x its range over the draws, {config_range:.4g}"),
                 (floor, f"the floor, {floor_why}")]
        if se is not None:
            stat = "extreme" if key.endswith((".min", ".max")) else "median"
            parts.append((self.SE_MULTIPLE * se, f"{self.SE_MULTIPLE:g} standard errors of the {stat} over the corner "
                                                 f"phases, {self.SE_MULTIPLE:g} x {se:.3g} (Suite.SE_MULTIPLE)"))
        tol, why = max(parts, key=lambda p: p[0])
        kind = "deterministic over the draws" if config_range == 0 else "moves with the rounding"
        others = "; ".join(f"{w}: {t:.4g}" for t, w in parts if w != why)
        return float(f"{tol:.4g}"), f"{kind}; {why} (the largest of: {others})"

    def floor(self, key: str, value: float) -> tuple[float, str]:  # pragma: no cover - abstract
        raise NotImplementedError

    def golden_path(self, golden_dir: str | Path | None = None) -> Path:
        return Path(golden_dir or GOLDEN_DIR) / f"{self.name}.json"

    def golden(self, golden_dir: str | Path | None = None) -> dict:
        """case -> figure -> :class:`Golden`. A bare number (a file of an earlier format, or written
        by hand) is judged by :meth:`default_tolerance`."""
        p = self.golden_path(golden_dir)
        if not p.is_file():
            raise FileNotFoundError(f"no golden file {p} for suite {self.name} (write one: hil regress --write-golden DIR)")
        out = {}
        for case, figs in json.loads(p.read_text())["cases"].items():
            out[case] = {}
            for key, g in figs.items():
                if isinstance(g, dict):
                    out[case][key] = Golden(g["value"], g.get("tolerance"), g.get("why", ""))
                else:
                    out[case][key] = Golden(g, *self.default_tolerance(case, key, g)) if g is not None else Golden(None, None)
        return out

    def compare(self, case: str, m: dict, want: dict | None) -> list[Figure]:
        """Every figure of ``case`` against ``want`` (its golden figures, :class:`Golden` each; None:
        no golden case)."""
        return self.judge(self.figures(m), want, lambda key: self.judged(key, m))

    @staticmethod
    def judge(got: dict, want: dict | None, judged=lambda key: True) -> list[Figure]:
        """Figures ``got`` (name -> value) against ``want``; ``judged(name)``: whether it counts."""
        want = want or {}
        out = []
        for key in sorted(set(got) | set(want)):
            g, w = got.get(key), want.get(key)
            if w is None:
                out.append(Figure(key, g, None, None, False))
            elif not judged(key) or (w.tolerance is None and g is not None and w.value is not None):
                out.append(Figure(key, g, w.value, w.tolerance, None))
            elif g is None or w.value is None:
                out.append(Figure(key, g, w.value, None, g == w.value))
            else:
                out.append(Figure(key, g, w.value, w.tolerance, abs(g - w.value) <= w.tolerance))
        return out

    def write_golden(self, results: dict, golden_dir: str | Path) -> Path:
        """One run's figures as a golden file (each with the default rule's tolerance, and a phase
        statistic's standard error as ``se``: what ``hil build golden`` reads)."""
        p = self.golden_path(golden_dir)
        p.parent.mkdir(parents=True, exist_ok=True)
        cases = {}
        for c, m in results.items():
            se = self.standard_errors(m)
            cases[c] = {}
            for key, v in self.figures(m).items():
                tol, why = self.default_tolerance(c, key, v) if v is not None else (None, "no value")
                entry = {"value": v, "tolerance": tol, "why": f"one run, the suite's default rule: {why}"}
                if not self.judged(key, m):
                    entry.update(tolerance=None, why="not judged in this run (the interlock stopped it)")
                if key in se:
                    entry["se"] = se[key]
                cases[c][key] = entry
        p.write_text(json.dumps({"suite": self.name, "cases": cases}, indent=1, sort_keys=True))
        return p


def _kinds(rig) -> dict:
    return {s.name: s.kind for s in rig.drivers.specs}


def _virtual_cut(rig) -> bool:
    return bool(rig.data.get("devices", {}).get("milling", {}).get("enabled", False))


# ---------------------------------------------------------------------------------- Paper I
@SUITES.register("paper1", "Paper I: hierarchical optimal contour control, cases I-X (and the apex law on I and V)")
class Paper1(Suite):
    name = "paper1"
    title = "Paper I: hierarchical optimal contour control"
    default_rig = "cnc-virtual"
    cases = ("I", "II", "III", "IV", "V", "VI", "VII", "VIII", "IX", "X", "I-apex", "V-apex")
    #: a lab's one-run golden file on a real rig (noise, no measured spread): 10 % + half an encoder count
    REL, ABS_UM = 0.10, 0.05

    def applicable(self, rig) -> str | None:
        if rig.machine != "cnc":
            return f"rig {rig.name} is a {rig.machine} rig; Paper I runs on the two-axis CNC"
        missing = MACHINES.get("cnc").missing(_kinds(rig))
        if missing:
            return f"rig {rig.name} lacks {', '.join(missing)}"
        if _virtual_cut(rig):
            return f"rig {rig.name} cuts (its virtual milling process is on); Paper I's cases are air cuts"
        return None

    def spec(self, case: str, ctx: Context):
        base, _, law = case.partition("-")
        q, qb = paper1.CASES[base]
        return paper1.RunSpec(contour="diamond" if base in paper1.DIAMOND_CASES else "freeform", q=q, q_b=qb,
                       corner_law=law or "eq26", rig=ctx.rig, mode=ctx.mode, overrides=tuple(ctx.overrides),
                       record=ctx.record)

    def run_case(self, case: str, ctx: Context) -> dict:
        return paper1.run(self.spec(case, ctx))

    def figures(self, m: dict) -> dict:
        f = {f"max.{k}": v for k, v in m["max_transient_um"].items()}
        f.update({f"steady.{k}": v for k, v in m["steady_rms_um"].items()})
        for corner, vals in m["corners"].items():
            f.update({f"{corner}.{k}": v for k, v in vals.items()})
        f["saturated_fraction"] = m["saturated_fraction"]
        return f

    def default_tolerance(self, case, key, v):
        if key == "saturated_fraction":
            return 0.01 + self.REL * abs(v), "10 % + 0.01 (a single run's spread is not measured)"
        return self.ABS_UM + self.REL * abs(v), "10 % + 0.05 um, half an encoder count (a single run's spread is not measured)"

    def floor(self, key, v):
        # lockstep runs of the same gains are the same run: a figure that does not move with the
        # rounding is held to 1 % (a tenth of the change the suite must catch) and ten times its
        # rounding (0.0001 um; the saturated fraction 1e-5)
        if key == "saturated_fraction":
            return 0.01 * abs(v) + 1e-4, "1 % + 1e-4 (a tenth of a 10 % change; ten times the figure's rounding)"
        return 0.01 * abs(v) + 0.001, "1 % + 0.001 um (a tenth of a 10 % change; ten times the figure's rounding)"


@SUITES.register("paper1-smooth", "Paper I's hierarchical controller with the smooth voltage law (issue 29): "
                                   "diamond I and V, freeform X, a CAM program with 3 mm arcs")
class Paper1Smooth(Paper1):
    """The smooth law (:class:`controllers.errorspace.SmoothLaw`) on Paper I's cases: the contour
    figures of :class:`Paper1` and the command's smoothness per axis (:mod:`experiments.smoothness`:
    step RMS, reversing steps, power above a quarter of the sampling rate, over the steady windows).
    Each axis's Coulomb friction is identified on the rig first (``hil identify cnc``, what a lab
    runs) and fed forward where the reference reverses."""

    name = "paper1-smooth"
    title = "Paper I with the smooth voltage law"
    cases = ("I", "V", "X", "cam")
    #: the CAM-style test program: 3 mm arcs at 8 mm/s (G2/G3), a dwell and Z moves
    CAM = Path(__file__).resolve().parents[1] / "tests" / "data" / "cam_arcs.nc"
    SMOOTH = ("step_rms_V", "reversing_steps", "power_above_quarter_fs", "above_quarter_fs_rms_V")

    @staticmethod
    def coulomb(axes: dict) -> tuple[float, float]:
        """The friction levels (mm/s) to feed forward, from ``hil identify cnc``'s figures: each axis's
        ``coulomb_mm_s`` is a velocity in units of its identified gain, so it is rescaled to the
        controller's (Paper I's) gain, ``Fc K_controller / K_identified``, for the volts to be the
        identified ones; and clamped at 0 (the fit reads about -0.025 mm/s on a friction-free plant:
        the counts' quantisation in its regressor)."""
        out = []
        for a, K in (("x", contour.PAPER1["K_x"]), ("y", contour.PAPER1["K_y"])):
            v = axes[a]
            out.append(round(max(0.0, v["coulomb_mm_s"] * K / v["K"]), 6))
        return out[0], out[1]

    def prepare(self, ctx: Context, progress: bool = False) -> dict:
        """Both axes identified on the rig (``hil identify cnc``: 6 s of voltage steps)."""
        rig, over = launch.load_private(ctx.rig, list(ctx.overrides), "identify")
        record = str(Path(ctx.workdir) / "paper1_smooth_identify.h5")
        return {"axes": identify_cnc(rig, ctx.rig, over, ctx.mode, record, start_devices=is_virtual(rig))}

    def spec(self, case: str, ctx: Context):
        coulomb = self.coulomb(ctx.prepared["axes"])
        if case == "cam":
            spec = paper1.RunSpec(contour=str(self.CAM), q=1e-3, q_b=0.1, rig=ctx.rig, mode=ctx.mode,
                                  overrides=tuple(ctx.overrides), record=ctx.record)
        else:
            spec = super().spec(case, ctx)
        spec.voltage_law, spec.coulomb_mm_s = "smooth", coulomb
        return spec

    def figures(self, m: dict) -> dict:
        f = super().figures(m)
        for out, w in m["smoothness"].items():
            f.update({f"{out}.steady.{k}": w["steady"][k] for k in self.SMOOTH})
        return f

    def default_tolerance(self, case, key, v):
        if key.endswith(self.SMOOTH):
            return 0.002 + self.REL * abs(v), "10 % + 0.002 (a single run's spread is not measured)"
        return super().default_tolerance(case, key, v)

    def floor(self, key, v):
        if key.endswith(self.SMOOTH):
            # the smoothness figures come from the counts' quantisation: they move with the rounding
            # more than the errors do; held to 2 % + 0.0005 (a tenth of a 20 % change)
            return 0.02 * abs(v) + 5e-4, "2 % + 0.0005 (a tenth of a 20 % change of a smoothness figure)"
        return super().floor(key, v)


# ---------------------------------------------------------------------------------- Paper II
@SUITES.register("paper2", "Paper II: hierarchical force-position control of micro end milling (cases I, VII, IX, XIV, XVI)")
class Paper2(Suite):
    name = "paper2"
    title = "Paper II: hierarchical force-position control of micro end milling"
    default_rig = "cnc-milling-virtual"
    cases = ("I", "VII", "IX", "XIV", "XVI")
    #: the identification grid (a 3 x 3 subset of hil identify milling's default, ~15 s)
    SPINDLES_RPM = (6000.0, 7000.0, 8000.0)
    DEPTHS_MM = (0.4, 0.5, 0.6)
    #: Each case runs at this many corner phases (``experiments.paper2.run.corner_phase_sizes``: the
    #: right corner moved over one tooth period). One run's corner is chaotic: which sample and
    #: which tooth pass meet the reversal, and whether the decentralized law's catch-up passes the
    #: 100 N interlock, move with the last bit of the identified model (another CPU's rounding).
    #: What is judged is the family: medians over the phases, the force's range, trips counted.
    PHASES = 8
    #: the figures of a run (with the phase statistics' names: ``<figure>.median`` etc.)
    RIGHT = ("ex", "ey", "contour", "force_error_N", "model_force_error_N")
    STEADY = ("ex_um", "ey_um", "contour_um", "force_error_N", "model_force_error_N")
    #: a lab's one-run golden file on a real rig: 10 % + 0.5 (um or N)
    REL, ABS = 0.10, 0.5

    def applicable(self, rig) -> str | None:
        if rig.machine != "cnc":
            return f"rig {rig.name} is a {rig.machine} rig; Paper II runs on the CNC with a dynamometer"
        try:
            paper2.need_milling_rig(rig, "Paper II")
        except ValueError as exc:
            return str(exc)
        return None

    def prepare(self, ctx: Context, progress: bool = False) -> dict:
        """The force model of eq. (18), identified on the rig itself."""
        out = Path(ctx.workdir) / "paper2_force_model.json"
        return {"identification": paper2_identify.identify(ctx.rig, list(ctx.overrides), spindles=self.SPINDLES_RPM,
                                            depths=self.DEPTHS_MM, mode=ctx.mode, out=str(out), progress=progress)}

    def run_case(self, case: str, ctx: Context) -> dict:
        """The case at :attr:`PHASES` corner phases, two runs at a time: the first run's metrics
        (the diamond as given; its record is ``ctx.record``), with ``phase_runs``: every run's
        figures and faults."""
        model = ctx.prepared["identification"]["model"]

        def spec(j, size=None):
            extra = {} if size is None else {"size_mm": size}
            return paper2.case_spec(case, model, rig=ctx.rig, mode=ctx.mode, overrides=tuple(ctx.overrides),
                             record=ctx.record if j == 0 else None, **extra)
        sizes, _ = paper2.corner_phase_sizes(spec(0), self.PHASES)
        if spec(0).controller == "hierarchical":          # the case's gain table once, before its runs share it
            ensure_milling_gains(paper2.settings_and_feed(spec(0), model)[0], progress=False)
        runs = fan_out(lambda j: paper2.run(spec(j, sizes[j])), list(range(self.PHASES)), 2, f"Paper II case {case}", False)
        m = dict(runs[0])
        m["phase_runs"] = [{"size_mm": r["size_mm"], "faults": r["faults"], "figures": self.run_figures(r)} for r in runs]
        return m

    def run_figures(self, m: dict) -> dict:
        """One run's figures."""
        r = m["corners"]["right"]
        f = {f"right.{k}": r[k] for k in self.RIGHT}
        f.update({f"steady.{k}": m["steady_rms"][k] for k in self.STEADY})
        f["max_force_N"] = m["max_force_N"]
        return f

    @staticmethod
    def _over_phases(m: dict, key: str) -> list[float]:
        """``key`` over the phase runs the interlock did not stop: after a stop the axes stand while
        the reference goes on, and a tripped run's corner force is the trip (~105 N against the
        untripped runs' ~65-95 N), so mixing them would make the statistics bimodal; the trips are
        a figure of their own (``trips``)."""
        return [p["figures"][key] for p in m["phase_runs"] if p["figures"].get(key) is not None and not p["faults"]]

    def figures(self, m: dict) -> dict:
        import numpy as np
        if "phase_runs" not in m:                       # one run (a lab's, or an older record)
            f = self.run_figures(m)
        else:
            f = {}
            for key in m["phase_runs"][0]["figures"]:
                vals = self._over_phases(m, key)
                f[f"{key}.median"] = round(float(np.median(vals)), 4) if vals else None
            for key in ("right.force_error_N", "max_force_N"):
                vals = self._over_phases(m, key)
                f[f"{key}.min"], f[f"{key}.max"] = (min(vals), max(vals)) if vals else (None, None)
            f["trips"] = sum(bool(p["faults"]) for p in m["phase_runs"])
        f["reference_feed_mm_s"] = m["reference_feed_mm_s"]
        return f

    #: the standard deviation of the largest (or smallest) of n draws of a unit normal, n = 5..8
    #: (Monte Carlo, 4e5 sets): an extreme over the phases moves by this many spreads s when a
    #: machine re-draws the family
    EXTREME_SD = {5: 0.669, 6: 0.645, 7: 0.625, 8: 0.611}

    def standard_errors(self, m: dict) -> dict:
        """The standard error of each phase statistic: a median's 1.2533 s / sqrt(n), s the phases'
        standard deviation (a median of n draws of a spread s); an extreme's (``.min``, ``.max``)
        :data:`EXTREME_SD` [n] s (the sampling spread of the largest of n draws)."""
        import numpy as np
        out = {}
        for key in m["phase_runs"][0]["figures"] if "phase_runs" in m else ():
            vals = self._over_phases(m, key)
            if len(vals) > 1:
                sd = float(np.std(vals, ddof=1))
                out[f"{key}.median"] = round(1.2533 * sd / np.sqrt(len(vals)), 5)
                if key in ("right.force_error_N", "max_force_N"):
                    ext = self.EXTREME_SD.get(len(vals), 0.611) * sd
                    out[f"{key}.min"] = out[f"{key}.max"] = round(ext, 5)
        return out

    def extreme_se_from_median(self, se_median: float) -> float:
        """An extreme's standard error from its median's, at the suite's phases (draws written
        before :meth:`standard_errors` gave extremes one): EXTREME_SD[n] s, s = se sqrt(n) / 1.2533."""
        n = self.PHASES
        return self.EXTREME_SD.get(n, 0.611) * se_median * n ** 0.5 / 1.2533

    def judged(self, key, m):
        # the steady figures of a run the interlock stopped are not a controller's
        return not (key.startswith("steady") and m["faults"] and "phase_runs" not in m)

    def default_tolerance(self, case, key, v):
        if key == "trips":
            return 0.0, "a lab's one run: the same count"
        return self.ABS + self.REL * abs(v), "10 % + 0.5 (a single run's spread is not measured)"

    def floor(self, key, v):
        if key == "trips":
            if v == 0:
                return 0.0, "0: no draw trips at any phase (a trip is a regression)"
            return 1.0, "one phase more or less (a trip at the edge is the rounding's)"
        if key == "reference_feed_mm_s":
            return 1e-4, "1e-4 mm/s (the model's inverse at the reference; ten times the figure's rounding)"
        unit = "N" if key.rsplit(".", 1)[0].endswith("N") else "um"
        return 0.02 * abs(v) + 0.01, f"2 % + 0.01 {unit} (ten times and a hundred times the figure's rounding)"


# ---------------------------------------------------------------------------------- Paper III
@SUITES.register("paper3", "Paper III: dash lines with the HMPC and the HGTC on two pastes, and a bubble release")
class Paper3(Suite):
    name = "paper3"
    title = "Paper III: hierarchical explicit MPC of extrusion (dash lines)"
    default_rig = "fef-virtual"
    cases = ("hmpc-gypsum", "hmpc-alumina", "hgtc-gypsum", "hgtc-alumina", "hmpc-gypsum-bubble")
    #: the suite's small explicit MPC (~25 s to build, cached); the full artifact's runs are in docs/paper3-gateway.md
    SMALL_BUILD = ("--points-per-axis", "3", "--validation-points", "200", "--train-scale", "0.2")
    SMALL_SETS = ("empc_points_per_axis=3", "empc_validation_points=200", "empc_train_scale=0.2")
    BUBBLE = ("devices.fef.bubbles.times_s=[3.0]", "devices.fef.bubbles.sizes_N=[60.0]")   # in the second dash
    #: a lab's one-run golden file (no measured spread): 10 % + one load-cell step, 0.02 mm, 30 ms
    REL, ABS = 0.10, {"N": 10.0, "mm": 0.02, "s": 0.03}
    #: what a figure that does not move with the rounding may move: under one load-cell step (7 N),
    #: two line-sensor steps (1 um each), two samples
    FLOOR = {"N": (1.0, "1 N (below one 7 N load-cell step: one step fails)"),
             "mm": (0.002, "0.002 mm (two 1 um steps of the line sensor)"),
             "s": (0.002, "0.002 s (two samples)")}

    def applicable(self, rig) -> str | None:
        kinds = _kinds(rig)
        missing = [f"{n} ({k})" for n, k in (("ram", "encoder"), ("force", "load_cell"), ("pmac", "pmac_feed"),
                                             ("pmac_start", "pmac_start"), ("line", "line_profile")) if kinds.get(n) != k]
        if rig.machine != "fef" or missing:
            return f"rig {rig.name} ({rig.machine}) lacks {', '.join(missing) or 'the FEF machine'}: Paper III prints dash lines"
        if not is_virtual(rig):
            return (f"rig {rig.name} is real: a dash-line case starts the virtual FEF's paste presets; "
                    "run hil control hmpc|hgtc against it instead")
        return None

    def prepare(self, ctx: Context, progress: bool = False) -> dict:
        r = subprocess.run([sys.executable, "-m", "experiments", "build", "empc", *self.SMALL_BUILD, "--json"],
                           capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            raise RuntimeError(f"the suite's explicit MPC could not be built: {r.stderr[-1000:]}")
        return {"empc": json.loads(r.stdout[r.stdout.index("{"):]) if "{" in r.stdout else {}}

    def spec(self, case: str, ctx: Context):
        controller, paste, *rest = case.split("-")
        sets = tuple(ctx.overrides)
        if controller == "hmpc":
            sets += self.SMALL_SETS
        if rest == ["bubble"]:
            sets += self.BUBBLE
        return paper3.DashSpec(f"{'alumina60' if paste == 'alumina' else paste}-run", controller, sets=sets, rig=ctx.rig,
                        mode=ctx.mode, record=ctx.record)

    def run_case(self, case: str, ctx: Context) -> dict:
        return paper3.run(self.spec(case, ctx))

    def figures(self, m: dict) -> dict:
        f = {}
        for d in m["dashes"]:
            i = d["dash"]
            for k, v in d.get("thickness_mm", {}).items():
                f[f"dash{i}.thickness_{k}_mm"] = v
            for k in ("force_overshoot_N", "time_to_force_s", "start_delay_s", "stop_delay_s", "bubble_recovery_s"):
                if d.get(k) is not None:
                    f[f"dash{i}.{k}"] = d[k]
        return f

    def default_tolerance(self, case, key, v):
        unit = key.rsplit("_", 1)[-1]
        return self.ABS[unit] + self.REL * abs(v), f"10 % + {self.ABS[unit]:g} {unit} (a single run's spread is not measured)"

    def floor(self, key, v):
        if key.endswith("thickness_std_mm"):     # a spread of 0.7-3 um: held relative, a rougher line fails
            return 0.25 * abs(v) + 0.0003, "25 % + 0.0003 mm (a dash's spread: a line twice as rough fails)"
        return self.FLOOR[key.rsplit("_", 1)[-1]]


def suite(name: str) -> Suite:
    return SUITES.get(name)()
