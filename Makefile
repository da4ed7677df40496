# Set-up and main entry points. `make demo` and `make test` set everything up on a fresh machine.
# TORCH_SPEC pins torch for this machine (the CPU wheel on disk); override for other machines,
# e.g. make test TORCH_SPEC='torch==2.9.1'. An unpinned torch would pull a multi-GB CUDA build.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.eventad-installed
DEMO_OUT ?= demo-out

.PHONY: setup demo test lint bench fuzz clean

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[export,dev,report]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/eventad demo --out $(DEMO_OUT)

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) .ci/import_contracts.py

bench: $(STAMP)
	@for b in bench/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

fuzz: $(STAMP)
	EVENTAD_FUZZ_EXAMPLES=2000 $(PY) -m pytest -q tests -k fuzz

clean:
	rm -rf $(DEMO_OUT) .pytest_cache .ruff_cache
