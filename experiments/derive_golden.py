"""``hil build golden``: the golden files derived from measured spread.

    hil build golden [--suite NAME ...] [--configs native,other,openblas,libm] [--draw LABEL=DIR ...]
                     [--keep-draws TAG] [--out DIR] [--work DIR]

Each suite runs (``hil regress --suite NAME --write-golden``, on the suite's default rig) once per
numeric configuration (:mod:`experiments.numerics`: other BLAS, SIMD and libm kernels, each
correct to rounding, as another CPU rounds), each with an empty artifact cache, so that its
off-line artifacts (gain tables, the identified force model, the trained explicit MPC) are built
under that configuration too. ``--draw LABEL=DIR`` adds a configuration's folder written by this
command elsewhere (``--work`` on another machine, of the same software) as one more draw;
``--keep-draws TAG`` keeps the draws the current golden files record (another machine's, labelled
``LABEL@TAG``) beside the new ones. Draws of
different software, and a configuration whose levers took no effect (it ran on the native
kernels), are refused; where a figure moves outside the current file's tolerance nothing is
written unless ``--accept-moved`` (a change of the figures is a decision, not a re-derivation).

Per case and figure, from the draws: the golden value is their median; the tolerance is the
suite's :meth:`~experiments.suites.Suite.derive_tolerance` of their range and, for Paper II's
statistics over corner phases, of the median's standard error over the phases; the file says why
beside every figure, and ``derived`` says what it was derived from (the configurations, what each
really ran on, the machine, the date, the command).

The package's files (``experiments/golden``) are written by this command; ``HIL_UPDATE_GOLDEN=1``
in the pytest suites is gone with it (one run's figures are not a golden file).
"""
from __future__ import annotations

import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from gateway import __version__

from . import numerics
from .registry import Experiment, experiment
from .regress import software_version
from .suites import GOLDEN_DIR, SUITES, suite


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_config(name: str, suites: list[str], work: Path, progress: bool = True) -> Path:
    """Every suite under configuration ``name``, into ``work/name`` (its golden files); returns it."""
    out = work / name
    for s in suites:
        t0 = time.perf_counter()
        env = numerics.environment(name)
        env["HIL_CACHE"] = str(work / f"cache-{name}")            # the artifacts built under this configuration
        cmd = [sys.executable, "-m", "experiments", "regress", "--rig", suite(s).default_rig, "--suite", s,
               "--write-golden", str(out), "--out", str(work / f"run-{name}-{s}"), "--no-plots", "--json"]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=3600)
        if r.returncode != 0:
            raise RuntimeError(f"{s} under {name}: hil regress failed ({r.returncode}): {r.stderr[-2000:]}")
        if progress:
            print(f"hil build golden: {s} under {name}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    (out / "numerics.json").write_text(json.dumps(numerics.show(name) | {"software": software_version(__version__)}, indent=1))
    return out


def check_draws(draws: dict[str, Path]) -> None:
    """Every draw ran the same software (a draw of other code is not rounding's spread), and no
    configuration ran on the native kernels (a lever that took no effect would be a second copy of
    the native draw, and make the spread look smaller than it is)."""
    info = {label: json.loads((d / "numerics.json").read_text()) for label, d in draws.items()
            if (d / "numerics.json").is_file()}
    missing = sorted(set(draws) - set(info))
    if missing:
        raise ValueError(f"draws {', '.join(missing)}: no numerics.json (not written by hil build golden); "
                         "every draw must be a configuration run by it, of the same software")
    versions = {label: i.get("software") for label, i in info.items()}
    if len(set(versions.values())) != 1:
        raise ValueError(f"the draws ran different software: {versions}")
    kernels = lambda i: {k: v for k, v in i.items() if k not in ("levers", "software")}     # noqa: E731
    if "native" in info:
        same = [label for label, i in info.items() if label != "native" and kernels(i) == kernels(info["native"])]
        if same:
            raise ValueError(f"configurations {', '.join(same)} ran on the native kernels (their levers took no "
                             "effect on this CPU): leave them out (--configs)")


def moved(suite_name: str, new: Path, old: Path) -> list[str]:
    """The figures of the new golden file that are outside the old one's tolerance (a change of the
    controller's figures, not of the rounding: to be accepted on purpose)."""
    s = suite(suite_name)
    if not s.golden_path(old).is_file():
        return []
    before, after = s.golden(old), s.golden(new)
    return [f"{c} {f.describe()}" for c, want in before.items()
            for f in s.judge({k: g.value for k, g in after.get(c, {}).items()}, want) if f.ok is False]


def _entries(path: Path) -> dict:
    """case -> figure -> (value, se or None, judged) of one draw's golden file (either format)."""
    cases = json.loads(path.read_text())["cases"]
    out = {}
    for c, figs in cases.items():
        out[c] = {}
        for k, g in figs.items():
            if isinstance(g, dict):
                out[c][k] = (g["value"], g.get("se"), g.get("tolerance") is not None)
            else:
                out[c][k] = (g, None, True)
    return out


def kept_draws(suite_name: str, golden_dir: Path, tag: str) -> dict | None:
    """The draws recorded in ``suite_name``'s current golden file (another machine's, of code whose
    figures are the same), as ``{"derived": its meta, "draws": {label@tag: case -> figure -> (value,
    None, True)}}``; None where the file records none. Their standard errors are not recorded: a
    figure's SE comes from the new draws."""
    p = suite(suite_name).golden_path(golden_dir)
    if not p.is_file():
        return None
    if not tag or "@" in tag:
        raise ValueError(f"--keep-draws {tag!r}: a name for the machine the current draws ran on (e.g. avx2-epyc), "
                         "without '@'")
    old = json.loads(p.read_text())
    draws: dict = {}
    for c, figs in old["cases"].items():
        for k, g in figs.items():
            if not isinstance(g, dict) or g.get("tolerance") is None:
                continue                        # not judged in the file: not a draw's value to keep
            for label, v in (g.get("draws") or {}).items():
                if "@" in label:
                    draws.setdefault(label, {}).setdefault(c, {})[k] = (v, None, v is not None)
                else:
                    draws.setdefault(f"{label}@{tag}", {}).setdefault(c, {})[k] = (v, None, v is not None)
    labels = {label for figs in old["cases"].values() for g in figs.values() if isinstance(g, dict)
              for label in (g.get("draws") or {})}
    if any(label.endswith(f"@{tag}") for label in labels) and any("@" not in label for label in labels):
        raise ValueError(f"{p} keeps draws tagged @{tag} already; its untagged draws (the last machine's) need "
                         "another tag (the machine they ran on)")
    return {"derived": old.get("derived", {}), "draws": draws} if draws else None


def derive(suite_name: str, draws: dict[str, Path], out_dir: Path, command: str, kept: dict | None = None) -> Path:
    """The golden file of ``suite_name`` from ``draws`` (label -> a directory of golden files) and
    ``kept`` (:func:`kept_draws`: an earlier file's draws, kept beside the new ones)."""
    s = suite(suite_name)
    got = {label: _entries(d / f"{suite_name}.json") for label, d in draws.items() if (d / f"{suite_name}.json").is_file()}
    if not got:
        raise FileNotFoundError(f"no draw has {suite_name}.json")
    primary = [label for label in got if label in numerics.CONFIGS] or list(got)
    if kept:
        got.update(kept["draws"])
    cases = {}
    for c in s.cases:
        cases[c] = {}
        keys = sorted({k for label in primary for k in got[label].get(c, {})})
        for k in keys:
            vals = [got[label][c][k] for label in got if k in got[label].get(c, {})]
            judged = [v for v, _, j in vals if j and v is not None]
            if not judged:
                cases[c][k] = {"value": None, "tolerance": None, "why": "no draw has a judged value"}
                continue
            center = statistics.median(judged)
            rng = max(judged) - min(judged)
            ses = [se for v, se, j in vals if se is not None and j]
            base, _, stat = k.rpartition(".")
            if not ses and stat in ("min", "max") and hasattr(s, "extreme_se_from_median"):
                # draws written before extremes had their own SE: from the median's, at the suite's phases
                med = [got[label][c].get(f"{base}.median", (None, None, False)) for label in got]
                ses = [s.extreme_se_from_median(se) for v, se, j in med if se is not None and j]
            tol, why = s.derive_tolerance(k, center, rng, max(ses) if ses else None)
            by = {label: got[label][c][k][0] for label in got if k in got[label].get(c, {})}
            cases[c][k] = {"value": round(center, 6), "tolerance": tol, "why": why, "draws": by}
    meta = {"command": command, "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "machine": f"{cpu_name()} ({platform.machine()}), python {platform.python_version()}",
            "draws": {label: _describe(d) for label, d in draws.items()},
            "rule": f"value: the median over the draws; tolerance: the largest of 2 x the draws' range, "
                    f"{s.SE_MULTIPLE:g} x a phase statistic's standard error, and the figure's floor (Suite.derive_tolerance)"}
    if kept:
        meta["kept_draws"] = kept["derived"]
    p = s.golden_path(out_dir)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps({"suite": suite_name, "derived": meta, "cases": cases}, indent=1, sort_keys=True))
    return p


def _describe(d: Path) -> dict | str:
    f = d / "numerics.json"
    return json.loads(f.read_text()) if f.is_file() else f"golden files in {d}"


@experiment
class BuildGolden(Experiment):
    """The golden files from the suites run under several numeric configurations (median, and tolerances from the spread)"""

    verb, name = "build", "golden"

    def add_arguments(self, p):
        p.add_argument("--suite", action="append", default=None, help=f"a suite (repeatable; default all: "
                                                                        f"{', '.join(SUITES.names())})")
        p.add_argument("--configs", default="native,other,openblas,libm",
                       help=f"numeric configurations to run under, comma-separated (of {', '.join(numerics.CONFIGS)})")
        p.add_argument("--draw", action="append", default=[], metavar="LABEL=DIR",
                       help="a configuration's files written elsewhere by hil build golden --work (another "
                            "machine's, of the same software) as one more draw")
        p.add_argument("--keep-draws", default=None, metavar="TAG",
                       help="keep the current golden files' draws beside the new ones, labelled LABEL@TAG (the "
                            "machine they ran on, e.g. avx2-epyc): a second CPU's draws added to the first's. Only "
                            "for draws of code whose figures are the same (git diff between their commits)")
        p.add_argument("--accept-moved", action="store_true",
                       help="write the files even where a figure moved outside the current file's tolerance")
        p.add_argument("--reuse", action="store_true", help="a configuration whose files are in --work already is not rerun")
        p.add_argument("--work", default=None, help="where each configuration's runs go (default: a temporary folder)")
        p.add_argument("--out", default=str(GOLDEN_DIR), help=f"where the golden files go (default {GOLDEN_DIR})")

    def main(self, args) -> int:
        suites = list(args.suite or SUITES.names())
        for n in suites:
            SUITES.get(n)
        configs = [c.strip() for c in args.configs.split(",") if c.strip()]
        for c in configs:
            numerics.environment(c)                     # an unknown one is refused before anything runs
        extra = {}
        for d in args.draw:
            label, sep, path = d.partition("=")
            if not sep or not Path(path).is_dir():
                raise ValueError(f"--draw {d!r}: expected LABEL=DIR with DIR a folder of golden files")
            extra[label] = Path(path)
        tmp = None
        if args.work is None:
            tmp = tempfile.TemporaryDirectory(prefix="hil-golden-")
        work = Path(args.work or tmp.name)
        work.mkdir(parents=True, exist_ok=True)
        draws = {}
        for c in configs:
            done = work / c
            if args.reuse and all((done / f"{n}.json").is_file() for n in suites) and (done / "numerics.json").is_file():
                draws[c] = done
            else:
                draws[c] = run_config(c, suites, work)
        draws.update(extra)
        check_draws(draws)
        command = "hil build golden " + " ".join(a for a in sys.argv[1:] if a not in ("build", "golden"))
        staged = work / "derived"
        for n in suites:
            kept = kept_draws(n, Path(args.out), args.keep_draws) if args.keep_draws else None
            if args.keep_draws and kept is None:
                raise ValueError(f"--keep-draws: {suite(n).golden_path(Path(args.out))} records no draws to keep")
            derive(n, draws, staged, command.strip(), kept)
        changed = {n: moved(n, staged, Path(args.out)) for n in suites}
        if any(changed.values()) and not args.accept_moved:
            for n, lines in changed.items():
                for line in lines:
                    print(f"hil build golden: {n} {line}", file=sys.stderr)
            print(f"hil build golden: {sum(map(len, changed.values()))} figures moved outside the current golden "
                  f"files' tolerances; nothing written (the new files are in {staged}); --accept-moved writes them",
                  file=sys.stderr)
            return 1
        for n in suites:
            src = suite(n).golden_path(staged)
            dst = suite(n).golden_path(args.out)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(src.read_text())
            print(f"wrote {dst}")
        if tmp is not None:
            tmp.cleanup()
        return 0
