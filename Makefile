# Two entry points, each doing all set-up on a fresh machine:
#   make demo   - the main job: synthetic data -> train on CPU -> eval -> analysis -> report folder
#   make test   - the test suite (plus ruff), with the deploy extra (ONNX export / onnxruntime parity tests)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo lint install clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,deploy]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check monocd tests benchmarks

test: $(STAMP) lint
	$(PY) -m pytest -n 2 tests

demo: $(STAMP)
	$(VENV)/bin/monocd demo --out runs/demo

clean:
	rm -rf $(VENV) runs .pytest_cache
