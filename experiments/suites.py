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
- ``figures(metrics)``: figure name -> value; ``tolerance(case, figure, golden, metrics)``: the
  allowed difference, or None where the figure is not judged (a run the interlock stopped has no
  steady state);
- ``golden``: the file of figures (``experiments/golden/<suite>.json``), ``{"tolerance": ...,
  "cases": {case: {figure: value}}}``; a lab keeps its own with ``hil regress --write-golden DIR``
  and compares with it with ``--golden DIR``.
"""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from hilconf import Registry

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
    tolerance_doc: dict = {}

    def applicable(self, rig) -> str | None:
        return None

    def prepare(self, ctx: Context, progress: bool = False) -> dict:
        return {}

    def run_case(self, case: str, ctx: Context) -> dict:      # pragma: no cover - abstract
        raise NotImplementedError

    def figures(self, m: dict) -> dict:                        # pragma: no cover - abstract
        raise NotImplementedError

    def tolerance(self, case: str, key: str, golden: float, m: dict) -> float | None:   # pragma: no cover
        raise NotImplementedError

    def golden_path(self, golden_dir: str | Path | None = None) -> Path:
        return Path(golden_dir or GOLDEN_DIR) / f"{self.name}.json"

    def golden(self, golden_dir: str | Path | None = None) -> dict:
        p = self.golden_path(golden_dir)
        if not p.is_file():
            raise FileNotFoundError(f"no golden file {p} for suite {self.name} (write one: hil regress --write-golden DIR)")
        return json.loads(p.read_text())["cases"]

    def compare(self, case: str, m: dict, want: dict | None) -> list[Figure]:
        """Every figure of ``case`` against ``want`` (its golden figures; None: no golden case)."""
        got = self.figures(m)
        want = want or {}
        out = []
        for key in sorted(set(got) | set(want)):
            g, v = got.get(key), want.get(key)
            if key not in want:
                out.append(Figure(key, g, None, None, False))
            elif g is None or v is None:
                out.append(Figure(key, g, v, None, g == v))
            else:
                t = self.tolerance(case, key, v, m)
                out.append(Figure(key, g, v, t, None if t is None else abs(g - v) <= t))
        return out

    def write_golden(self, results: dict, golden_dir: str | Path) -> Path:
        p = self.golden_path(golden_dir)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps({"tolerance": self.tolerance_doc,
                                 "cases": {c: self.figures(m) for c, m in results.items()}}, indent=1, sort_keys=True))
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
    REL, ABS_UM = 0.10, 0.05
    tolerance_doc = {"relative": REL, "absolute_um": ABS_UM}

    def applicable(self, rig) -> str | None:
        from drivers.machines import MACHINES
        if rig.machine != "cnc":
            return f"rig {rig.name} is a {rig.machine} rig; Paper I runs on the two-axis CNC"
        missing = MACHINES.get("cnc").missing(_kinds(rig))
        if missing:
            return f"rig {rig.name} lacks {', '.join(missing)}"
        if _virtual_cut(rig):
            return f"rig {rig.name} cuts (its virtual milling process is on); Paper I's cases are air cuts"
        return None

    def spec(self, case: str, ctx: Context):
        from .contour import CASES, DIAMOND_CASES, RunSpec
        base, _, law = case.partition("-")
        q, qb = CASES[base]
        return RunSpec(contour="diamond" if base in DIAMOND_CASES else "freeform", q=q, q_b=qb,
                       corner_law=law or "eq26", rig=ctx.rig, mode=ctx.mode, overrides=tuple(ctx.overrides),
                       record=ctx.record)

    def run_case(self, case: str, ctx: Context) -> dict:
        from .contour import run
        return run(self.spec(case, ctx))

    def figures(self, m: dict) -> dict:
        f = {f"max.{k}": v for k, v in m["max_transient_um"].items()}
        f.update({f"steady.{k}": v for k, v in m["steady_rms_um"].items()})
        for corner, vals in m["corners"].items():
            f.update({f"{corner}.{k}": v for k, v in vals.items()})
        f["saturated_fraction"] = m["saturated_fraction"]
        return f

    def tolerance(self, case, key, v, m):
        return self.ABS_UM + self.REL * abs(v) if key != "saturated_fraction" else 0.01 + self.REL * v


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
    REL, ABS = 0.10, 0.5
    tolerance_doc = {"relative": REL, "absolute": ABS}

    def applicable(self, rig) -> str | None:
        from .milling import _need_milling_rig
        if rig.machine != "cnc":
            return f"rig {rig.name} is a {rig.machine} rig; Paper II runs on the CNC with a dynamometer"
        try:
            _need_milling_rig(rig, "Paper II")
        except ValueError as exc:
            return str(exc)
        return None

    def prepare(self, ctx: Context, progress: bool = False) -> dict:
        """The force model of eq. (18), identified on the rig itself."""
        from .milling import identify
        out = Path(ctx.workdir) / "paper2_force_model.json"
        return {"identification": identify(ctx.rig, list(ctx.overrides), spindles=self.SPINDLES_RPM,
                                            depths=self.DEPTHS_MM, mode=ctx.mode, out=str(out), progress=progress)}

    def run_case(self, case: str, ctx: Context) -> dict:
        from .milling import case_spec, run
        spec = case_spec(case, ctx.prepared["identification"]["model"], rig=ctx.rig, mode=ctx.mode,
                         overrides=tuple(ctx.overrides), record=ctx.record)
        return run(spec)

    def figures(self, m: dict) -> dict:
        r = m["corners"]["right"]
        f = {f"right.{k}": r[k] for k in ("ex", "ey", "contour", "force_error_N", "model_force_error_N")}
        f.update({f"steady.{k}": v for k, v in m["steady_rms"].items()})
        f["max_force_N"] = m["max_force_N"]
        f["reference_feed_mm_s"] = m["reference_feed_mm_s"]
        return f

    def tolerance(self, case, key, v, m):
        # the steady figures of a run the interlock stopped are not a controller's
        return None if m["faults"] and key.startswith("steady") else self.ABS + self.REL * abs(v)


# ---------------------------------------------------------------------------------- Paper III
@SUITES.register("paper3", "Paper III: dash lines with the HMPC and the HGTC on two pastes, and a bubble release")
class Paper3(Suite):
    name = "paper3"
    title = "Paper III: hierarchical explicit MPC of extrusion (dash lines)"
    default_rig = "fef-virtual"
    cases = ("hmpc-gypsum", "hmpc-alumina", "hgtc-gypsum", "hgtc-alumina", "hmpc-gypsum-bubble")
    #: the suite's small explicit MPC (~25 s to build, cached); the full artifact's runs are in the README
    SMALL_BUILD = ("--points-per-axis", "3", "--validation-points", "200", "--train-scale", "0.2")
    SMALL_SETS = ("empc_points_per_axis=3", "empc_validation_points=200", "empc_train_scale=0.2")
    BUBBLE = ("devices.fef.bubbles.times_s=[3.0]", "devices.fef.bubbles.sizes_N=[60.0]")   # in the second dash
    REL, ABS = 0.10, {"N": 10.0, "mm": 0.02, "s": 0.03}
    tolerance_doc = {"relative": REL, "absolute": ABS}

    def applicable(self, rig) -> str | None:
        kinds = _kinds(rig)
        missing = [f"{n} ({k})" for n, k in (("ram", "encoder"), ("force", "load_cell"), ("pmac", "pmac_feed"),
                                             ("pmac_start", "pmac_start"), ("line", "line_profile")) if kinds.get(n) != k]
        if rig.machine != "fef" or missing:
            return f"rig {rig.name} ({rig.machine}) lacks {', '.join(missing) or 'the FEF machine'}: Paper III prints dash lines"
        from gateway.launch import is_virtual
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
        from .dashline import DashSpec
        controller, paste, *rest = case.split("-")
        sets = tuple(ctx.overrides)
        if controller == "hmpc":
            sets += self.SMALL_SETS
        if rest == ["bubble"]:
            sets += self.BUBBLE
        return DashSpec(f"{'alumina60' if paste == 'alumina' else paste}-run", controller, sets=sets, rig=ctx.rig,
                        mode=ctx.mode, record=ctx.record)

    def run_case(self, case: str, ctx: Context) -> dict:
        from .dashline import run
        return run(self.spec(case, ctx))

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

    def tolerance(self, case, key, v, m):
        return self.ABS[key.rsplit("_", 1)[-1]] + self.REL * abs(v)


def suite(name: str) -> Suite:
    return SUITES.get(name)()
