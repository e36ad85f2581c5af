# Set-up and entry points. `make test` and `make demo` work from a fresh clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-other-kernels demo bench clean

# The golden HIL suites and the determinism tests, run a second time on other floating-point kernels
# (experiments/numerics.py: OpenBLAS Sandybridge, numpy's x86-64-v2 loops, glibc's SSE2 libm, torch
# without AVX), as another CPU rounds: a figure that holds only on this CPU's rounding fails here.
OTHER_KERNEL_TESTS := tests/unit/test_numerics.py tests/hil/test_paper1.py tests/hil/test_paper2.py \
	tests/hil/test_paper3_dashline.py tests/hil/test_gateway.py::test_lockstep_runs_are_deterministic \
	tests/unit/test_paper3_empc.py::test_a_stopped_build_resumes_and_the_grid_is_deterministic

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

test-other-kernels: $(STAMP)
	$(PY) -m experiments.numerics other -- $(PY) -m pytest $(OTHER_KERNEL_TESTS)

demo: $(STAMP)
	$(VENV)/bin/hil schema
	$(VENV)/bin/hil wire selftest
	mkdir -p out
	$(VENV)/bin/hil identify cnc --rig cnc-virtual --record out/identify.h5
	$(VENV)/bin/hil record summary out/identify.h5
	$(VENV)/bin/hil record plot out/identify.h5 --out out/identify.png
	$(VENV)/bin/hil demo contour --out out/demo
	$(VENV)/bin/hil demo dashline --out out/demo

bench: $(STAMP)
	$(VENV)/bin/hil bench codec --json

clean:
	rm -rf $(VENV) build *.egg-info
