"""``pip install .`` (not editable) gives every package and data file: ``hil run contour`` works
from a directory outside the checkout, importing nothing from it."""
from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _setuptools_major() -> int:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return int(version("setuptools").split(".")[0])
    except (PackageNotFoundError, ValueError):
        return 0


def test_a_plain_install_runs_a_contour_outside_the_checkout(tmp_path):
    # from a copy of the sources: a build/ left in the checkout must not leak stale files in
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__",
                                                             ".pytest_cache", "out"))
    target = tmp_path / "site"
    # the build backend pyproject.toml asks for: this environment's if it has it, else pip fetches it
    isolation = ["--no-build-isolation"] if _setuptools_major() >= 77 else []
    build = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", *isolation,
                            "--target", str(target), str(src)], capture_output=True, text=True, timeout=300,
                           cwd=tmp_path)
    assert build.returncode == 0, build.stderr[-2000:]
    assert "warning" not in build.stderr.lower(), build.stderr[-2000:]
    for data in ("drivers/rig.dbc", "gateway/rigs/cnc-virtual.toml", "gateway/rigs/fef-virtual.toml",
                 "hiltools/scope.html", "experiments/golden/paper1.json", "experiments/golden/paper2.json",
                 "experiments/golden/paper3.json"):
        assert (target / data).is_file(), data
    # a fresh interpreter environment: the installed packages, then this one's dependencies
    # (its site-packages as a plain path: the checkout's editable-install hook is not run)
    env_dir = tmp_path / "env"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    sp = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip())
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (sp / "00-hil.pth").write_text(f"{target}\n" + "".join(f"{p}\n" for p in deps))
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSAFEPATH")}
    where = subprocess.run([str(py), "-c", "import gateway, experiments, hilconf, hillink, hiltools, controllers, virtual_hw, drivers;"
                            "print('\\n'.join(m.__file__ for m in (gateway, experiments, hilconf, hillink, hiltools, controllers, "
                            "virtual_hw, drivers)))"],
                           capture_output=True, text=True, cwd=work, env=env, check=True).stdout.split()
    assert all(p.startswith(str(target)) for p in where) and len(where) == 8, where
    listing = subprocess.run([str(py), "-m", "hiltools", "--help"], capture_output=True, text=True, cwd=work, env=env)
    assert listing.returncode == 0 and all(v in listing.stdout for v in ("gateway", "control", "virtual", "regress")), \
        listing.stdout + listing.stderr              # the installed entry points name every verb
    run = subprocess.run([str(py), "-m", "hiltools", "run", "contour", "--contour", "diamond", "--size", "2", "--json"],
                         capture_output=True, text=True, cwd=work, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    m = json.loads(run.stdout)
    assert m["faults"] == [] and m["samples"] > 500 and m["max_transient_um"]["contour"] > 0
    assert not list(work.iterdir())          # nothing left behind in the working directory
