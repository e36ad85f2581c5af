# Set-up and entry points. `make test` and `make demo` work from a fresh clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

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
