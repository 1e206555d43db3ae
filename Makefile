PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.fxtgen-installed

.PHONY: help venv test test-fast lint format typecheck demo clean bench

help:  ## this list
	@grep -E '^[a-z-]+:.*## ' Makefile | sed 's/:.*## /\t/' | expand -t 12

venv: $(STAMP)  ## the .venv with fxtgen (editable) and the dev tools

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

# one pytest-xdist worker per core, idle workers stealing queued tests (every test writes only
# under its tmp_path; the simulator cache and the run's compiled controllers, tests/conftest.py,
# are keyed by content and built by atomic rename)
PYTEST := $(VENV)/bin/python -m pytest -q -n auto --dist worksteal

test: venv  ## the whole suite (what CI runs)
	$(PYTEST)

test-fast: venv  ## the inner loop: every test not marked slow
	$(PYTEST) -m 'not slow'

lint: venv  ## ruff check, ruff format --check, mypy
	$(VENV)/bin/ruff check fxtgen tests benchmarks
	$(VENV)/bin/ruff format --check fxtgen tests benchmarks
	$(VENV)/bin/mypy fxtgen

format: venv  ## ruff format and the fixable ruff checks
	$(VENV)/bin/ruff format fxtgen tests benchmarks
	$(VENV)/bin/ruff check --fix fxtgen tests benchmarks

demo: venv  ## set up, then check, simulate, plot, build and verify the paper's example
	mkdir -p out
	$(VENV)/bin/fxtgen check examples/paper_example_a.yaml
	$(VENV)/bin/fxtgen simulate examples/paper_example_a.yaml --nominal --plot out/paper_example_a \
		--json out/paper_example_a.json --csv out/paper_example_a.csv
	$(VENV)/bin/fxtgen simulate examples/paper_example_a.yaml --plot out/paper_example_a_true_plant \
		--json out/paper_example_a_true_plant.json
	$(VENV)/bin/fxtgen build examples/paper_example_a.yaml -o out/generated
	$(VENV)/bin/fxtgen verify examples/paper_example_a.yaml --json out/paper_example_a_verify.json

clean:  ## remove build products (not .venv)
	rm -rf out build *.egg-info .pytest_cache .ruff_cache $(STAMP)
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -exec rm -rf {} +

bench: venv  ## every benchmark in one run, into benchmarks/run.md (results.md: the curated log)
	$(VENV)/bin/python benchmarks/run_all.py --out benchmarks/run.md --plot benchmarks/run-scaling.png
