"""``hil control new NAME``: a lab's own controller package, outside this repository, that works.

It writes a package with one controller (per-axis proportional position hold, its settings with
units and ranges), its entry point (group ``hil.controllers``, so ``hil control NAME`` finds it once
the package is installed: ``pip install -e DIR``) and a test that steps it against a rig
description, with no gateway. docs/tutorial-controller.md walks through the same files (a test
checks that the tutorial shows exactly what this writes, and runs it through the gateway).
"""
from __future__ import annotations

import keyword
import re
from pathlib import Path

from .registry import discover

#: a controller's command-line name: lower case, digits and dashes, starting with a letter
NAME_RE = re.compile(r"^[a-z][a-z0-9-]{0,39}$")


class ScaffoldError(ValueError):
    """The name, the package or the folder cannot take a new controller."""


def _class_name(name: str) -> str:
    return "".join(w.capitalize() for w in name.split("-"))


PYPROJECT = '''\
[build-system]
requires = ["setuptools>=77"]
build-backend = "setuptools.build_meta"

[project]
name = "{package}"
version = "0.1.0"
description = "{cls}: a controller for the HIL gateway ({name})"
requires-python = ">=3.11"
# the HIL gateway (hil-gateway) is installed in the same environment

[project.entry-points."hil.controllers"]
{name} = "{package}.{module}:{cls}"

[tool.setuptools]
packages = ["{package}"]
'''

CONTROLLER = '''\
"""{cls}: holds each axis at a set point with a proportional law (``hil control {name}``)."""
from __future__ import annotations

from dataclasses import dataclass

from controllers.base import Controller, ControllerError
from hillink.protocol import RigInfo, Sample
from hilconf import setting


@dataclass(frozen=True)
class {cls}Settings:
    """Per-axis proportional hold: ``u = kp_V_per_mm (setpoint - position)``, clamped to ``limit_V``;
    each axis held where it is at the first sample, moved by ``offset_mm``."""

    offset_mm: float = setting(0.0, unit="mm", minval=-50.0, maxval=50.0, doc="set point: start + this")
    kp_V_per_mm: float = setting(20.0, unit="V/mm", minval=0.0, maxval=1e4, doc="proportional gain")
    limit_V: float = setting(10.0, unit="V", above=0.0, maxval=10.0, doc="output saturation")


class {cls}(Controller):
    """Holds each axis at its start position plus offset_mm (proportional, clamped)"""

    name = "{name}"
    Settings = {cls}Settings

    def reset(self, rig: RigInfo) -> None:
        super().reset(rig)
        # an output u_<axis> drives the input <axis>_mm (u_x -> x_mm on the CNC)
        self.inputs = [f"{{o[2:]}}_mm" for o in rig.output_names]
        missing = [i for i in self.inputs if i not in rig.signal_names]
        if missing:
            raise ControllerError(f"rig {{rig.name}} has no position input {{', '.join(missing)}}")
        self.setpoints_mm: list[float] | None = None
        self.u_V = [0.0] * len(self.inputs)         # the command, reused every sample

    def resume(self, sample: Sample) -> None:
        """A reset released outputs the gateway held: keep the set points (captured again, they
        would creep by offset_mm at every reset); there is no other state to forget."""

    def step(self, sample: Sample) -> list[float]:
        s = self.settings
        if self.setpoints_mm is None:               # the first sample: hold where each axis is
            self.setpoints_mm = [sample[i] + s.offset_mm for i in self.inputs]
        for j, i in enumerate(self.inputs):
            v = s.kp_V_per_mm * (self.setpoints_mm[j] - sample[i])
            self.u_V[j] = max(-s.limit_V, min(s.limit_V, v))
        return self.u_V
'''

TEST = '''\
"""{cls} against a rig description, no gateway: ``python -m pytest tests``."""
import pytest

from controllers.base import ControllerError, parse_settings
from hillink.protocol import OutputInfo, RigInfo, Sample, SignalInfo

from {package}.{module} import {cls}

RIG = RigInfo("bench", "cnc", 1e-3, "lockstep", (SignalInfo("x_mm", "mm"), SignalInfo("y_mm", "mm")),
              (OutputInfo("u_x", "V", -10.0, 10.0, 0.0), OutputInfo("u_y", "V", -10.0, 10.0, 0.0)))
INDEX = {{"x_mm": 0, "y_mm": 1}}


def step(ctl, k, x_mm, y_mm):
    return list(ctl.step(Sample(k, k * RIG.sample_period_s, [x_mm, y_mm], INDEX)))


def test_it_pushes_each_axis_towards_its_set_point_and_clamps():
    ctl = {cls}(parse_settings({cls}.Settings, ["offset_mm=0.1", "kp_V_per_mm=20", "limit_V=1.5"]))
    ctl.reset(RIG)
    assert step(ctl, 0, 1.0, 2.0) == pytest.approx([1.5, 1.5])      # 20 V/mm x 0.1 mm = 2 V: clamped
    assert step(ctl, 1, 1.05, 2.2) == pytest.approx([1.0, -1.5])    # half way on x; y past it


def test_a_resume_after_a_reset_keeps_the_set_points():
    ctl = {cls}(parse_settings({cls}.Settings, ["offset_mm=0.1"]))
    ctl.reset(RIG)
    step(ctl, 0, 1.0, 2.0)
    ctl.resume(Sample(5, 0.005, [1.3, 2.0], INDEX, resumed=True))
    assert step(ctl, 5, 1.3, 2.0) == pytest.approx([-4.0, 2.0])     # back to 1.1 mm, not 1.4


def test_bad_settings_and_rigs_are_refused():
    with pytest.raises(ControllerError, match="kp_V_per_mm"):
        parse_settings({cls}.Settings, ["kp_V_per_mm=-1"])
    ctl = {cls}()
    with pytest.raises(ControllerError, match="no position input"):
        ctl.reset(RigInfo("fef", "fef", 1e-3, "lockstep", (SignalInfo("force_N", "N"),),
                          (OutputInfo("u_ram", "V", -10.0, 10.0, 0.0),)))
'''


#: this project's top-level packages: a lab's package may not take one's name (it would shadow it)
PROJECT_PACKAGES = ("hilconf", "hillink", "drivers", "gateway", "virtual_hw", "controllers", "experiments", "hiltools")


def files(name: str, package: str) -> dict[str, str]:
    """The skeleton's files (relative path -> text) for controller ``name`` in ``package``."""
    if not NAME_RE.match(name) or name == "new" or keyword.iskeyword(name.replace("-", "_")):
        raise ScaffoldError(f"controller name {name!r}: lower-case letters, digits and dashes, starting with a "
                            "letter, at most 40, not a Python keyword nor 'new' (e.g. my-hold)")
    if not package.isidentifier() or keyword.iskeyword(package) or package in PROJECT_PACKAGES:
        raise ScaffoldError(f"package {package!r}: a Python identifier that is not one of this project's packages "
                            "(e.g. mylab)")
    if name in discover():
        raise ScaffoldError(f"controller name {name!r} is taken (hil control --help lists the controllers)")
    module, cls = name.replace("-", "_"), _class_name(name)
    fmt = {"name": name, "package": package, "module": module, "cls": cls}
    return {"pyproject.toml": PYPROJECT.format(**fmt),
            f"{package}/__init__.py": f'"""{package}: a lab\'s controllers for the HIL gateway."""\n',
            f"{package}/{module}.py": CONTROLLER.format(**fmt),
            f"tests/test_{module}.py": TEST.format(**fmt)}


def write(name: str, package: str, out_dir: Path) -> list[Path]:
    """Write the skeleton under ``out_dir`` (created); an existing file is never overwritten."""
    out_dir = Path(out_dir)
    todo = {out_dir / rel: text for rel, text in files(name, package).items()}
    there = [str(p) for p in todo if p.exists()]
    if there:
        raise ScaffoldError(f"{', '.join(there)} exist(s) already; nothing was written (choose another --out)")
    for p, text in todo.items():
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return list(todo)
