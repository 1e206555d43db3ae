PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.fxtgen-installed

.PHONY: venv test lint demo clean bench

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: venv
	$(VENV)/bin/python -m pytest -q

lint: venv
	$(VENV)/bin/ruff check fxtgen tests benchmarks

demo: venv
	mkdir -p out
	$(VENV)/bin/fxtgen check examples/paper_example_a.yaml
	$(VENV)/bin/fxtgen simulate examples/paper_example_a.yaml --nominal --plot out/paper_example_a \
		--json out/paper_example_a.json --csv out/paper_example_a.csv
	$(VENV)/bin/fxtgen simulate examples/paper_example_a.yaml --plot out/paper_example_a_true_plant \
		--json out/paper_example_a_true_plant.json
	$(VENV)/bin/fxtgen build examples/paper_example_a.yaml -o out/generated
	$(VENV)/bin/fxtgen verify examples/paper_example_a.yaml --json out/paper_example_a_verify.json

clean:
	rm -rf out build *.egg-info .pytest_cache .ruff_cache $(STAMP)
	find . -path ./$(VENV) -prune -o -name __pycache__ -type d -exec rm -rf {} +

bench: venv
	$(VENV)/bin/python benchmarks/run_all.py --out benchmarks/results.md --plot benchmarks/scaling.png
