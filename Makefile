# Two entry points, each doing all set-up on a fresh machine:
#   make demo   - the main job: synthetic data -> train on CPU -> eval -> analysis -> report folder
#                 (make demo-long: the longer, better run)
#   make test   - the test suite (plus ruff)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo demo-long lint install clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check monocd tests benchmarks

test: $(STAMP) lint
	$(PY) -m pytest -n 2 tests

demo: $(STAMP)
	$(VENV)/bin/monocd demo --out runs/demo

demo-long: $(STAMP)
	$(VENV)/bin/monocd demo --long --out runs/demo_long

clean:
	rm -rf $(VENV) runs .pytest_cache
