"""Where rig files are found: one lookup for every process (the gateway and the virtual rig read
the whole file through :mod:`drivers.rigfile`; a controller reads only its endpoints through
:func:`hillink.protocol.rig_endpoints`), so a rig name means the same file to all three.

A name is looked up in the folders of ``$HIL_RIGS`` (``os.pathsep``-separated, in order: a lab's
own rigs), then in the built-in rigs (``gateway/rigs/*.toml``, shipped in the gateway package and
located by path, so that the lower packages can read them without importing it). A ``.toml`` path
is taken as it is.
"""
from __future__ import annotations

import os
from pathlib import Path

#: the built-in rigs
BUILTIN_RIGS_DIR = Path(__file__).resolve().parent.parent / "gateway" / "rigs"
#: the environment variable naming a lab's own rig folders, searched by name before the built-in rigs
RIGS_ENV = "HIL_RIGS"


class RigNotFound(ValueError):
    """No rig of that name or path; the message lists the rigs there are."""


def rig_dirs() -> list[Path]:
    """Where rigs are found by name: ``$HIL_RIGS``'s folders, in order, then the built-in rigs."""
    extra = [Path(d).expanduser() for d in os.environ.get(RIGS_ENV, "").split(os.pathsep) if d]
    return [*extra, BUILTIN_RIGS_DIR]


def list_rigs() -> list[str]:
    """The rigs found by name (a lab's rig of a built-in name comes first and hides it)."""
    return sorted({p.stem for d in rig_dirs() if d.is_dir() for p in d.glob("*.toml")})


def find_rig(name_or_path: str | Path) -> Path:
    """The file of a rig name (first of :func:`rig_dirs`) or a path; :class:`RigNotFound` otherwise."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise RigNotFound(f"rig file {p} does not exist")
        return p
    for d in rig_dirs():
        cand = d / f"{name_or_path}.toml"
        if cand.is_file():
            return cand
    bad = [str(d) for d in rig_dirs()[:-1] if not d.is_dir()]
    raise RigNotFound(f"no rig named {name_or_path!r}; rigs: {', '.join(list_rigs())} (or give a path to a .toml "
                      f"file, or put its folder on ${RIGS_ENV})"
                      + (f"; ${RIGS_ENV} names folders that do not exist: {', '.join(bad)}" if bad else ""))
