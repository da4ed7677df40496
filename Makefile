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

# Every benchmark that needs no input of yours, each writing bench/results/<name>.json and a
# short table (bench/README.md lists them, and the scripts that need a bundle and a clip).
BENCH_OUT ?= bench/results
bench: $(STAMP)
	mkdir -p $(BENCH_OUT)
	$(VENV)/bin/eventad bench async --out $(BENCH_OUT)/async.json
	$(VENV)/bin/eventad bench budget --out $(BENCH_OUT)/budget.json
	$(VENV)/bin/eventad bench quantize --out $(BENCH_OUT)/quantize.json
	$(VENV)/bin/eventad bench eval --out $(BENCH_OUT)/eval.json
	$(VENV)/bin/eventad bench graph-cost --out $(BENCH_OUT)/graph-cost.json
	$(PY) bench/bench_kernels.py --quick --out $(BENCH_OUT)/kernels.json
	$(PY) bench/bench_pipeline.py --out $(BENCH_OUT)/pipeline.json
	$(PY) bench/bench_readers.py --json $(BENCH_OUT)/readers.json
	$(PY) bench/bench_v2e.py --out $(BENCH_OUT)/v2e.json

fuzz: $(STAMP)
	EVENTAD_FUZZ_EXAMPLES=2000 $(PY) -m pytest -q tests -k fuzz

clean:
	rm -rf $(DEMO_OUT) .pytest_cache .ruff_cache
