# VILTA — every target installs what it needs first (make setup), so a fresh clone needs only Python.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test lint format bench train render inspect analyze clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: on these machines 2.13.0 is the local CPU wheel.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

test: lint
	$(PY) -m pytest

bench: setup
	$(PY) -m benchmarks

render: setup
	$(PY) -m actors.render --map $(or $(MAP),town-a) --seed $(or $(SEED),0) --out $(or $(OUT),town-a.png)

inspect: setup
	$(PY) -m services.inspect --map $(or $(MAP),town-a) --seed $(or $(SEED),3) --out $(or $(OUT),edits)

analyze: setup
	$(PY) -m services.analyze --n $(or $(N),100) --backend $(or $(BACKEND),scripted)

train: setup
	@echo "make train arrives with the distributed-training issue (learner, actors, scheduler);"
	@echo "until then the world can be looked at with: make render  (or python -m actors.render --help)"
	@exit 2

clean:
	rm -rf $(VENV) bench .pytest_cache .ruff_cache
