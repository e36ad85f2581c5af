"""The numeric configurations (experiments.numerics): each lever of ``other`` really changes the
kernel it names (a renamed variable would otherwise test nothing: numpy 2.4 refuses its older
feature names with only a printed line), and a process run under one says so."""
import os
import platform

import pytest

from experiments import numerics

_CPU = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
pytestmark = pytest.mark.skipif(platform.machine() != "x86_64" or " avx " not in _CPU,
                                reason="the numeric configurations' levers are x86-64 kernels that need AVX")


@pytest.fixture(scope="module")
def native():
    return numerics.show("native")


@pytest.fixture(scope="module")
def other():
    return numerics.show("other")


def test_each_lever_of_the_other_configuration_changes_its_kernel(native, other):
    assert native["openblas"] and set(native["openblas"]) == set(other["openblas"])      # numpy's and scipy's
    assert set(other["openblas"].values()) == {"Sandybridge"}
    if set(native["openblas"].values()) != {"Sandybridge"}:
        assert native["openblas"] != other["openblas"]
    assert other["numpy_simd"] == []                    # the x86-64-v2 baseline only
    assert other["torch_cpu"] == "DEFAULT"
    if " fma " in _CPU and " avx2 " in _CPU:            # a CPU with what the levers take away
        assert native["numpy_simd"] != [] and native["torch_cpu"] != "DEFAULT"
        assert native["libm"] != other["libm"]          # glibc's SSE2 libm rounds some results otherwise
    assert other["levers"] == numerics.CONFIGS["other"] and native["levers"] == {}


def test_one_lever_configurations_change_only_their_kernel(native):
    blas, libm = numerics.show("openblas"), numerics.show("libm")
    assert set(blas["openblas"].values()) == {"Sandybridge"} and blas["libm"] == native["libm"]
    assert libm["openblas"] == native["openblas"] and libm["numpy_simd"] == native["numpy_simd"]


def test_a_configurations_environment_unsets_the_other_levers():
    env = numerics.environment("openblas", {"PATH": "/bin", "GLIBC_TUNABLES": "x", "ATEN_CPU_CAPABILITY": "avx2"})
    assert env == {"PATH": "/bin", "OPENBLAS_CORETYPE": "Sandybridge"}
    with pytest.raises(ValueError, match="'avx9': allowed native, other, openblas, libm"):
        numerics.environment("avx9")


def test_this_process_runs_on_the_kernels_its_environment_names():
    """Under ``make test-other-kernels`` this suite's own process is on the other kernels (so the
    golden suites run there really are); natively it is on the native ones."""
    here = numerics.active()
    if os.environ.get("OPENBLAS_CORETYPE") == "Sandybridge":
        assert set(here["openblas"].values()) == {"Sandybridge"}
    if os.environ.get("NPY_DISABLE_CPU_FEATURES") == numerics.CONFIGS["other"]["NPY_DISABLE_CPU_FEATURES"]:
        assert here["numpy_simd"] == [] and here["torch_cpu"] == "DEFAULT"
    assert here["levers"] == {k: os.environ[k] for k in numerics.LEVERS if k in os.environ}
