"""Numeric configurations: which floating-point kernels a process runs on, switched by environment
variables, so that a result which holds only on one CPU's rounding is seen failing on one machine.

Every kernel below is correct to rounding; each rounds differently from the native one, as another
CPU would (one without AVX2/FMA, or one whose BLAS picks another kernel):

- ``OPENBLAS_CORETYPE=Sandybridge``: OpenBLAS (numpy's and scipy's, both built ``DYNAMIC_ARCH``)
  runs its Sandybridge kernels (AVX, no FMA) instead of the native Haswell/Zen/SkylakeX ones;
- ``NPY_DISABLE_CPU_FEATURES="X86_V3 X86_V4 AVX512_ICL AVX512_SPR"``: numpy's own SIMD loops
  (sums, products, exp/log) fall back to the x86-64-v2 baseline. numpy 2.4 names its dispatch
  targets by micro-architecture level; the older names (``AVX2 FMA3 AVX512F ...``) change
  nothing (numpy prints a line saying it cannot disable them, to stderr, and goes on);
- ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA,-AVX``: glibc's libm (``math.exp``, ``pow``,
  ``sin``, ... of Python and numpy's scalar paths) picks its SSE2 variants instead of the FMA ones;
- ``ATEN_CPU_CAPABILITY=default`` and ``MKL_ENABLE_INSTRUCTIONS=SSE4_2``: torch's vectorised
  kernels and its MKL BLAS (the explicit MPC's training) without AVX.

``other`` switches all of them; ``openblas`` and ``libm`` one lever each (to see which one a figure
moves with). These levers are for x86-64 with AVX (another architecture has other kernels and
other names; ``Sandybridge`` needs AVX). ``python -m experiments.numerics NAME -- COMMAND ...`` runs a command under one;
``python -m experiments.numerics --show [NAME]`` prints what a process under it really runs on
(:func:`active`), which a test compares with the native one, so a lever that stops working (a
renamed variable, as numpy's were) fails instead of silently testing nothing.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

CONFIGS: dict[str, dict[str, str]] = {
    "native": {},
    "other": {"OPENBLAS_CORETYPE": "Sandybridge",
              "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
              "GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX",
              "ATEN_CPU_CAPABILITY": "default",
              "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"},
    "openblas": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "libm": {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX"},
}
#: the variables any configuration sets: a configuration's environment has the others unset
LEVERS = sorted({k for env in CONFIGS.values() for k in env})


def environment(name: str, base: dict | None = None) -> dict:
    """``base`` (default: this process's environment) with configuration ``name``'s levers set and
    every other lever unset."""
    if name not in CONFIGS:
        raise ValueError(f"numeric configuration {name!r}: allowed {', '.join(CONFIGS)}")
    env = {k: v for k, v in (os.environ if base is None else base).items() if k not in LEVERS}
    env.update(CONFIGS[name])
    return env


def _openblas_cores() -> dict:
    """The OpenBLAS kernel set numpy's and scipy's libraries chose (their ``get_corename``)."""
    import ctypes
    import glob

    import numpy
    import scipy
    out = {}
    for pkg, mod in (("numpy", numpy), ("scipy", scipy)):
        libs = os.path.join(os.path.dirname(mod.__file__), os.pardir, f"{pkg}.libs", "*openblas*")
        for path in sorted(glob.glob(libs)):
            lib = ctypes.CDLL(path)
            for sym in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
                fn = getattr(lib, sym, None)
                if fn is not None:
                    fn.restype = ctypes.c_char_p
                    out[f"{pkg}:{os.path.basename(path)}"] = fn().decode()
                    break
    return out


def _libm_fingerprint() -> str:
    """A hash of libm's results over fixed arguments (``exp``, ``pow``, ``log``, ``sin``, ``cos``,
    ``atan2``): another variant of libm rounds some of them differently."""
    import hashlib
    import math
    import random
    import struct
    r, h = random.Random(1), hashlib.sha1()
    for _ in range(20000):
        x = r.uniform(0.01, 50.0)
        for v in (math.exp(-x / 7), math.pow(x, 1.96), math.log(x), math.sin(x), math.cos(x), math.atan2(x, 3.3)):
            h.update(struct.pack("d", v))
    return h.hexdigest()[:12]


def active() -> dict:
    """What this process's floating point runs on: OpenBLAS's kernels, numpy's SIMD targets in use,
    torch's CPU capability, and libm's fingerprint."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    import torch
    return {"openblas": _openblas_cores(),
            "numpy_simd": sorted(t for t in __cpu_dispatch__ if __cpu_features__.get(t)),
            "torch_cpu": torch.backends.cpu.get_cpu_capability(),
            "libm": _libm_fingerprint(),
            "levers": {k: os.environ[k] for k in LEVERS if k in os.environ}}


def show(name: str) -> dict:
    """:func:`active` of a fresh process under configuration ``name``."""
    r = subprocess.run([sys.executable, "-m", "experiments.numerics", "--show"], env=environment(name),
                       capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"numerics --show under {name!r} failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout)


def main(argv: list[str]) -> int:
    usage = ("usage: python -m experiments.numerics NAME -- COMMAND ...  |  python -m experiments.numerics --show [NAME]"
             f"\n  NAME: {', '.join(CONFIGS)}")
    if argv[:1] == ["--show"]:
        print(json.dumps(show(argv[1]) if len(argv) > 1 else active(), indent=1))
        return 0
    if len(argv) < 3 or argv[1] != "--" or argv[0] not in CONFIGS:
        print(usage, file=sys.stderr)
        return 2
    env = environment(argv[0])
    sys.stdout.flush()
    os.execvpe(argv[2], argv[2:], env)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
