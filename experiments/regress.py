"""``hil regress --rig RIG``: the registered HIL regression suites, run through the gateway against a
rig, every figure compared with its golden value, a report a person reads and a JUnit file a CI
server reads.

    hil regress --rig RIG [--suite NAME ...] [--case NAME ...] [--mode realtime|lockstep]
                [--out DIR] [--workers N | --scheduler ADDRESS] [--golden DIR] [--write-golden DIR]
                [--no-plots] [--json]

- The suites are :mod:`experiments.suites` (Paper I, II, III), the ones the pytest HIL tests use.
  A suite that cannot run on the rig (no dynamometer, no ram) is skipped with its reason.
- A virtual rig runs in lockstep by default, a real rig in realtime (its cases one after another:
  there is one machine).
- On a virtual rig the cases are independent (each its three processes on a private bus), so
  they run two at a time here, or fanned out over Dask: ``--workers N`` starts a local cluster of N
  worker processes, ``--scheduler tcp://HOST:8786`` uses a lab's running one (its workers need this
  package installed and a shared file system for ``--out`` and ``$HIL_CACHE``). Each case's three
  processes run together on the worker that took it; the report says which.
- ``DIR/report.md``: per suite and case the pass/fail of every figure (value, golden, tolerance),
  where it ran, its record and a plot of it; ``DIR/junit.xml``: one testcase per case (failures
  name the figures out of tolerance), one skipped testcase per skipped suite;
  ``DIR/results.json``: everything, the runs' metrics included.
- Exit 0 when every figure is within its tolerance, 1 on any failure, 2 on bad usage.

``--golden DIR`` compares with another set of golden files (a lab's own real-rig baseline,
written by ``--write-golden DIR`` from a run it trusts).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from xml.etree import ElementTree as ET

from gateway import __version__
from gateway.config import load_rig
from hilconf.arguments import RIG, add
from hiltools.launch import is_virtual
from hiltools.records import plot

from .cluster import SchedulerError, dask_client
from .suites import SUITES, Context, suite

USAGE_ERROR = 2


def _where() -> str:
    """Where a case ran: the Dask worker's address, else this host and process."""
    try:
        from distributed import get_worker
        return f"dask worker {get_worker().address} ({socket.gethostname()})"
    except (ImportError, ValueError):
        return f"{socket.gethostname()} pid {os.getpid()}"


def software_version(version: str) -> str:
    """The package version, and the git commit when it runs from a checkout ("0.1.0 (git 1f53b92-dirty)")."""
    import subprocess
    try:
        r = subprocess.run(["git", "-C", str(Path(__file__).parent), "describe", "--always", "--dirty"],
                           capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return version
    return f"{version} (git {r.stdout.strip()})" if r.returncode == 0 and r.stdout.strip() else version


def run_case(suite_name: str, case: str, ctx: Context) -> dict:
    """One case on whichever process runs it (a thread here, a Dask worker there): its metrics, or
    the error that stopped it, with where and how long."""
    t0 = time.perf_counter()
    where = _where()
    try:
        m = suite(suite_name).run_case(case, ctx)
        return {"metrics": m, "error": None, "where": where, "wall_s": round(time.perf_counter() - t0, 2)}
    except Exception as exc:                 # one case failing is that case's result, not the run's end
        return {"metrics": None, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=5),
                "where": where, "wall_s": round(time.perf_counter() - t0, 2)}


class _Local:
    """Cases ``n`` at a time on threads of this process (each starts its own three processes)."""

    def __init__(self, n: int):
        from concurrent.futures import ThreadPoolExecutor
        self.pool = ThreadPoolExecutor(max_workers=n)
        self.where = f"this host, {n} at a time"

    def submit(self, *args):
        return self.pool.submit(run_case, *args)

    def close(self):
        self.pool.shutdown()


class _Dask:
    """Cases fanned out over a Dask cluster (:func:`experiments.cluster.dask_client`): a local one
    of ``workers`` single-threaded processes, or the one at ``scheduler``."""

    def __init__(self, workers: int | None, scheduler: str | None):
        self._cm = dask_client(workers or 1, scheduler)
        self.client = self._cm.__enter__()
        self.where = f"Dask scheduler {scheduler}" if scheduler else f"a local Dask cluster of {workers} workers"

    def submit(self, *args):
        return self.client.submit(run_case, *args, pure=False)

    def close(self):
        self._cm.__exit__(None, None, None)


def regress(rig: str, suites: list[str] | None = None, cases: list[str] | None = None, mode: str | None = None,
            out: str | Path = "regress", workers: int | None = None, scheduler: str | None = None,
            overrides: tuple = (), golden_dir: str | None = None, write_golden: str | None = None,
            plots: bool = True, progress: bool = True) -> dict:
    """Run the suites on ``rig`` and write the report; returns the results (``passed``: every figure
    within its tolerance in every case that ran)."""

    names = list(suites or SUITES.names())
    for n in names:
        SUITES.get(n)                                    # an unknown suite is refused with the known ones
    the_rig, virtual, mode = _checked_rig(rig, overrides, mode, workers, scheduler)
    out = Path(out).resolve()
    res = {"rig": the_rig.name, "rig_arg": rig, "virtual": virtual, "mode": mode, "software_version": software_version(__version__),
           "started": datetime.now(timezone.utc).isoformat(timespec="seconds"), "overrides": list(overrides),
           "golden_dir": str(golden_dir) if golden_dir else "(the package's)", "suites": {}}
    plan = _plan(names, cases, the_rig, res)
    (out / "records").mkdir(parents=True, exist_ok=True)
    bar = _progress_bar(progress, sum(len(v) for v in plan.values()))
    executor = None
    t0 = time.perf_counter()
    try:
        if plan:
            executor = _Local(2 if virtual else 1) if not (workers or scheduler) else _Dask(workers, scheduler)
            res["ran_on"] = executor.where
        for n, want in plan.items():
            _run_suite(res["suites"][n], n, want, executor, Context(rig, tuple(overrides), mode, None, {}, str(out)),
                       golden_dir, write_golden, bar)
    finally:
        if bar is not None:
            bar.close()
        if executor is not None:
            executor.close()
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    _summarise(res)
    _write_outputs(res, out, plots)
    return res


def _checked_rig(rig: str, overrides: tuple, mode: str | None, workers: int | None, scheduler: str | None):
    """The rig loaded, whether it is virtual, and the mode (its default filled in); bad combinations refused."""
    the_rig = load_rig(rig, list(overrides))
    virtual = is_virtual(the_rig)
    mode = mode or ("lockstep" if virtual else "realtime")
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"--mode {mode!r}: allowed lockstep, realtime")
    if not virtual and (workers or scheduler):
        raise ValueError(f"rig {the_rig.name} is real: its cases run one after another on it (no --workers/--scheduler)")
    if workers is not None and workers < 1:
        raise ValueError(f"--workers {workers}: at least 1")
    return the_rig, virtual, mode


def _plan(names: list[str], cases: list[str] | None, the_rig, res: dict) -> dict:
    """The cases to run per suite that can run (each suite's entry put in ``res``); an unknown ``--case`` refused."""
    plan = {}
    for n in names:
        s = suite(n)
        why = s.applicable(the_rig)
        want = [c for c in s.cases if not cases or c in cases]
        if cases and not want and why is None:
            why = f"none of the cases {', '.join(cases)} is one of its cases ({', '.join(s.cases)})"
        res["suites"][n] = {"title": s.title, "skipped": why, "cases": {}, "prepared": None}
        if why is None:
            plan[n] = want
    if cases:
        known = {c for n in names for c in suite(n).cases}
        unknown = [c for c in cases if c not in known]
        if unknown:
            raise ValueError(f"--case {', '.join(unknown)}: not a case of the suites run; known: {', '.join(sorted(known))}")
    return plan


def _progress_bar(progress: bool, total: int):
    """A tqdm bar over the ``total`` cases on stderr when it is a terminal, else None."""
    if progress and total and sys.stderr.isatty():
        from tqdm import tqdm
        return tqdm(total=total, desc="hil regress", unit="case", file=sys.stderr)
    return None


def _run_suite(sr: dict, n: str, want: list[str], executor, ctx: Context, golden_dir: str | None,
               write_golden: str | None, bar) -> None:
    """One suite: prepared, its cases run on ``executor`` and judged into ``sr`` (its golden file written with ``write_golden``)."""
    s = suite(n)
    try:
        ctx.prepared = s.prepare(ctx, progress=False)
    except Exception as exc:
        _preparation_failed(sr, want, exc, bar)
        return
    sr["prepared"] = _brief(ctx.prepared)
    try:
        golden = s.golden(golden_dir) if not write_golden else {}
        golden_error = None
    except FileNotFoundError as exc:
        golden, golden_error = {}, str(exc)
    futures = {}
    for c in want:
        rec = str(Path(ctx.workdir) / "records" / f"{n}_{_safe(c)}.h5")
        futures[c] = executor.submit(n, c, Context(ctx.rig, ctx.overrides, ctx.mode, rec, ctx.prepared, ctx.workdir))
    for c in want:
        r = futures[c].result()
        r["record"] = str(Path(ctx.workdir) / "records" / f"{n}_{_safe(c)}.h5")
        _judge(r, s, c, golden, golden_error, write_golden)
        sr["cases"][c] = r
        if bar is not None:
            bar.update(1)
    if write_golden:
        done = {c: r["metrics"] for c, r in sr["cases"].items() if r["metrics"] is not None}
        sr["golden_written"] = str(s.write_golden(done, write_golden))


def _preparation_failed(sr: dict, want: list[str], exc: Exception, bar) -> None:
    """A suite whose preparation raised ``exc``: every case it wanted failed with that reason."""
    sr["prepare_error"] = f"{type(exc).__name__}: {exc}"
    for c in want:
        sr["cases"][c] = {"metrics": None, "error": f"the suite's preparation failed: {exc}",
                          "where": _where(), "wall_s": 0.0, "passed": False, "figures": []}
    if bar is not None:
        bar.update(len(want))


def _judge(r: dict, s, c: str, golden: dict, golden_error: str | None, write_golden: str | None) -> None:
    """Case ``c``'s result ``r`` judged in place: its figures against the golden values, ``passed``."""
    if r["metrics"] is None:
        r.update(passed=False, figures=[])
    elif write_golden:
        r.update(passed=True, figures=[])
    else:
        figs = s.compare(c, r["metrics"], golden.get(c))
        r["figures"] = [f.__dict__ for f in figs]
        r["failed"] = [f.describe() for f in figs if f.ok is False]
        if golden_error:
            r["failed"].insert(0, golden_error)
        r["passed"] = not r["failed"]


def _summarise(res: dict) -> None:
    """The run's counts in ``res``: cases run and failed, suites skipped, ``passed``."""
    ran = [r for sr in res["suites"].values() for r in sr["cases"].values()]
    res["cases_run"] = len(ran)
    res["cases_failed"] = sum(not r["passed"] for r in ran)
    res["suites_skipped"] = sorted(n for n, sr in res["suites"].items() if sr["skipped"])
    res["passed"] = res["cases_failed"] == 0


def _write_outputs(res: dict, out: Path, plots: bool) -> None:
    """The plots (with ``plots``), ``results.json``, ``report.md`` and ``junit.xml`` in ``out``."""
    if plots:
        _plots(res, out)
    res["report"] = str(out / "report.md")
    res["junit"] = str(out / "junit.xml")
    (out / "results.json").write_text(json.dumps(res, indent=1, default=str))
    write_markdown(res, out / "report.md")
    write_junit(res, out / "junit.xml")


def _safe(case: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in case)


def _brief(prepared: dict) -> dict:
    """What the report says of a suite's preparation (not its bulk: the identification's points)."""
    out = {}
    for k, v in prepared.items():
        if isinstance(v, dict):
            out[k] = {kk: vv for kk, vv in v.items() if not isinstance(vv, (list, dict))}
        else:
            out[k] = v
    return out


def _recorded(r: dict) -> bool:
    """Whether a case left a record (a suite whose preparation failed ran none)."""
    return bool(r.get("record")) and Path(r["record"]).is_file()


def _plots(res: dict, out: Path) -> None:
    (out / "plots").mkdir(exist_ok=True)
    for n, sr in res["suites"].items():
        for c, r in sr["cases"].items():
            if _recorded(r):
                try:
                    r["plot"] = str(plot(r["record"], out / "plots" / f"{n}_{_safe(c)}.png"))
                except Exception as exc:       # a record that cannot be drawn is said, not fatal
                    r["plot_error"] = f"{type(exc).__name__}: {exc}"


def _fmt(v) -> str:
    if v is None:
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def write_markdown(res: dict, path: Path) -> None:
    L = [f"# HIL regression on {res['rig']}", "",
         f"- rig: `{res['rig_arg']}` ({'virtual' if res['virtual'] else 'real'}), mode {res['mode']}"
         + (f", `--set` {', '.join(res['overrides'])}" if res["overrides"] else ""),
         f"- software version {res['software_version']}, started {res['started']}, {res['wall_s']} s"
         + (f", cases ran on {res['ran_on']}" if res.get("ran_on") else ""),
         f"- golden files: {res['golden_dir']}",
         f"- **{'PASSED' if res['passed'] else 'FAILED'}**: {res['cases_run'] - res['cases_failed']} of "
         f"{res['cases_run']} cases passed; suites skipped: {', '.join(res['suites_skipped']) or 'none'}", "",
         "| suite | case | result | figures out of tolerance | ran on | wall s |", "|---|---|---|---|---|---|"]
    for n, sr in res["suites"].items():
        if sr["skipped"]:
            L.append(f"| {n} | - | skipped: {sr['skipped']} | | | |")
        for c, r in sr["cases"].items():
            bad = "; ".join(r.get("failed", [])) or (r["error"] or "")
            L.append(f"| {n} | {c} | {'pass' if r['passed'] else 'FAIL'} | {bad} | {r['where']} | {r['wall_s']} |")
    for n, sr in res["suites"].items():
        L += ["", f"## {n}: {sr['title']}", ""]
        if sr["skipped"]:
            L += [f"Skipped: {sr['skipped']}."]
            continue
        if sr.get("prepared"):
            L += [f"Prepared: `{json.dumps(sr['prepared'], default=str)}`", ""]
        for c, r in sr["cases"].items():
            L += [f"### {n} case {c}: {'pass' if r['passed'] else 'FAIL'}", "",
                  f"Ran on {r['where']} in {r['wall_s']} s; "
                  + (f"record `{r['record']}`." if _recorded(r) else "no record (it stopped before one was written)."), ""]
            if r["error"]:
                L += ["```", r.get("traceback") or r["error"], "```", ""]
                continue
            if r.get("plot"):
                L += [f"![{n} {c}]({Path(r['plot']).relative_to(path.parent)})", ""]
            if r["figures"]:
                L += ["| figure | value | golden | tolerance | result |", "|---|---|---|---|---|"]
                for f in r["figures"]:
                    ok = "not judged" if f["ok"] is None else ("pass" if f["ok"] else "**FAIL**")
                    L.append(f"| {f['name']} | {_fmt(f['value'])} | {_fmt(f['golden'])} | {_fmt(f['tolerance'])} | {ok} |")
                L.append("")
    path.write_text("\n".join(L) + "\n")


def write_junit(res: dict, path: Path) -> None:
    root = ET.Element("testsuites", name=f"hil regress {res['rig']}", tests=str(res["cases_run"] + len(res["suites_skipped"])),
                      failures=str(res["cases_failed"]), skipped=str(len(res["suites_skipped"])), time=str(res["wall_s"]))
    for n, sr in res["suites"].items():
        cases = sr["cases"]
        ts = ET.SubElement(root, "testsuite", name=n, tests=str(len(cases) or 1),
                           failures=str(sum(not r["passed"] for r in cases.values())),
                           skipped="1" if sr["skipped"] else "0", hostname=socket.gethostname(),
                           time=str(round(sum(r["wall_s"] for r in cases.values()), 2)), timestamp=res["started"])
        props = ET.SubElement(ts, "properties")
        for k in ("rig", "mode", "software_version", "golden_dir"):
            ET.SubElement(props, "property", name=k, value=str(res[k]))
        if sr["skipped"]:
            tc = ET.SubElement(ts, "testcase", classname=f"regress.{n}", name=n, time="0")
            ET.SubElement(tc, "skipped", message=sr["skipped"])
        for c, r in cases.items():
            tc = ET.SubElement(ts, "testcase", classname=f"regress.{n}", name=c, time=str(r["wall_s"]))
            if r["error"]:
                e = ET.SubElement(tc, "error", message=r["error"][:500])
                e.text = r.get("traceback") or r["error"]
            elif not r["passed"]:
                f = ET.SubElement(tc, "failure", message="; ".join(r["failed"])[:1000])
                f.text = "\n".join(r["failed"])
            so = ET.SubElement(tc, "system-out")
            so.text = f"ran on {r['where']}\nrecord {r['record'] if _recorded(r) else '(none)'}\n"
    ET.indent(root)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="hil regress", description="the HIL regression suites against a rig, "
                                 "each figure against its golden value; a report and a JUnit file")
    add(ap, RIG)
    ap.add_argument("--suite", action="append", default=None, help=f"a suite to run (repeatable; default all: "
                                                                   f"{', '.join(SUITES.names())})")
    ap.add_argument("--case", action="append", default=None, help="only this case (repeatable)")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default=None,
                    help="default: lockstep on a virtual rig, realtime on a real one")
    ap.add_argument("--out", default="regress", help="folder for the report, JUnit file, records and plots (default ./regress)")
    ap.add_argument("--workers", type=int, default=None, help="fan the cases out over a local Dask cluster of N workers")
    ap.add_argument("--scheduler", default=None, help="fan them out over a running Dask cluster (tcp://HOST:PORT)")
    ap.add_argument("--golden", default=None, metavar="DIR", help="compare with the golden files in DIR (default: the package's)")
    ap.add_argument("--write-golden", default=None, metavar="DIR", help="write this run's figures as golden files to DIR")
    ap.add_argument("--no-plots", action="store_true", help="no plot per case in the report")
    ap.add_argument("--json", action="store_true", help="print the results (without the runs' metrics) as JSON")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.workers and args.scheduler:
        print("hil regress: error: --workers and --scheduler exclude each other", file=sys.stderr)
        return USAGE_ERROR
    try:
        res = regress(args.rig, args.suite, args.case, args.mode, args.out, args.workers, args.scheduler,
                      tuple(args.overrides), args.golden, args.write_golden, not args.no_plots, not args.json)
    except (ValueError, KeyError, FileNotFoundError, SchedulerError) as exc:
        print(f"hil regress: error: {exc}", file=sys.stderr)
        return USAGE_ERROR
    if args.json:
        slim = json.loads(json.dumps(res, default=str))
        for sr in slim["suites"].values():
            for r in sr["cases"].values():
                r.pop("metrics", None)
        print(json.dumps(slim, indent=1))
    else:
        for n, sr in res["suites"].items():
            if sr["skipped"]:
                print(f"{n}: skipped ({sr['skipped']})")
                continue
            for c, r in sr["cases"].items():
                print(f"{n} {c}: {'pass' if r['passed'] else 'FAIL'}"
                      + ("" if r["passed"] else f" ({'; '.join(r.get('failed', [])) or r['error']})"))
        print(f"{'PASSED' if res['passed'] else 'FAILED'}: {res['cases_run'] - res['cases_failed']} of {res['cases_run']} "
              f"cases in {res['wall_s']} s; report {res['report']}, JUnit {res['junit']}")
    return 0 if res["passed"] else 1
