# VILTA — every target installs what it needs first (make setup), so a fresh clone needs only Python.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test browser lint format bench train up eval experiment campaign learning render inspect analyze clean compose-test swarm-up vlm-check metadrive export

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: on these machines 2.13.0 is the local CPU wheel.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,xosc]'
	touch $(STAMP)

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

test: lint browser metadrive
	$(PY) -m pytest

# The browser for the /ui test (tests/editor_service/test_ui.py): Debian's chromium, installed where
# apt-get can (as root); elsewhere that test skips and says why.
browser:
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
		apt-get update -qq && apt-get install -y -qq chromium >/dev/null; } || \
		echo "make: no chromium (and no root apt-get to install it): the /ui browser test will skip"

# MetaDrive (pyproject's sd-check extra) in a virtualenv of its own, for the test that runs its
# sanity_check on exported scenarios: in .venv its opencv-python would replace opencv-python-headless.
# Where it cannot install, that test skips and says why.
MD_VENV := .venv-metadrive
metadrive: $(MD_VENV)/.installed

$(MD_VENV)/.installed: pyproject.toml | setup
	@$(PYTHON) -m venv $(MD_VENV) && if $(MD_VENV)/bin/pip install --quiet $$($(PY) -c "import tomllib; \
		print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['sd-check'])"); \
		then touch $@; else echo "make: MetaDrive did not install: the SD sanity_check test will skip"; fi

# Every edited encounter of a run's edit log (LOG=: any edit log, e.g. make analyze's) as ScenarioNet SD
# scenarios (<run>/export/sd/) or OpenSCENARIO (FORMAT=xosc).
export: setup
	$(PY) -m services.export $(if $(LOG),--log $(LOG),--run $(RUN)) --format $(or $(FORMAT),sd) $(if $(OUT),--out $(OUT)) \
		$(if $(MAP),--map $(MAP))

bench: setup
	$(PY) -m benchmarks $(foreach suite,$(subst $(comma), ,$(ONLY)),--only $(suite)) $(if $(QUICK),--quick)

render: setup
	$(PY) -m actors.render --map $(or $(MAP),town-a) --seed $(or $(SEED),0) --out $(or $(OUT),town-a.png)

inspect: setup
	$(PY) -m services.inspect --map $(or $(MAP),town-a) --seed $(or $(SEED),3) --out $(or $(OUT),edits) --k $(or $(K),1)

analyze: setup
	$(PY) -m services.analyze --n $(or $(N),100) --backend $(or $(BACKEND),scripted) --threats $(or $(THREATS),table) --k $(or $(K),1)

# One recorded scene through the configured VLM backend, before a long training (docs/vlm.md): exits
# non-zero, with the reason, when the VLM is unreachable or answers badly.
vlm-check: setup
	$(PY) -m services.vlm_check $(if $(BACKEND),--backend $(BACKEND)) $(if $(SCENE),--scene $(SCENE)) \
		$(if $(OUT),--out $(OUT))

# The run's knobs. Unset ones stay unset, so a named CONFIG (configs/<name>.yaml) can supply them;
# the services' own defaults apply last (RATIO 8, OBS vector, BACKEND scripted, ACTORS 2, ...).
TRAIN_VARS := RATIO STEPS ACTORS ENVS_PER_ACTOR OBS BACKEND SEED DEVICE PRECISION PIN_CPUS LEARNING_STARTS CONFIG RESUME RUN_ID
export $(foreach v,$(TRAIN_VARS),$(if $(filter-out undefined,$(origin $(v))),$(v)))

train: setup
	$(PY) -m services.train

# The same launcher as train (the same CPU split, a named run folder), with no step limit.
up: setup
	STEPS=$(or $(STEPS),0) $(PY) -m services.train

# Make splits function arguments on commas, so the default list is spelled with a $(comma).
comma := ,
DEFAULT_MAPS := town-a$(comma)town-b$(comma)town-c

eval: setup
	$(PY) -m services.evaluate --run $(RUN) --maps $(or $(MAPS),$(DEFAULT_MAPS)) \
		--episodes $(or $(EPISODES),10) $(if $(filter 1 yes true,$(VIDEO)),--video) \
		$(if $(EVAL_DURATION),--duration $(EVAL_DURATION)) $(if $(OUT),--out $(OUT))

experiment: setup
	$(PY) -m services.experiment --configs $(or $(CONFIGS),sac$(comma)vilta) --seeds $(or $(SEEDS),1) \
		$(if $(STEPS),--steps $(STEPS)) $(if $(LEARNING_STARTS),--learning-starts $(LEARNING_STARTS)) \
		$(if $(EPISODES),--episodes $(EPISODES)) $(if $(MAPS),--maps $(MAPS)) $(if $(NAME),--name $(NAME)) \
		$(if $(CHECKPOINT_EVERY),--checkpoint-every $(CHECKPOINT_EVERY)) $(if $(ANALYZE),--analyze $(ANALYZE)) \
		$(if $(ANALYZE_K),--analyze-k $(ANALYZE_K)) $(if $(filter 1 yes true,$(REPORT_ONLY)),--report-only) \
		$(if $(filter 1 yes true,$(SEQUENTIAL)),--sequential)

# The project's committed experiments, in the order they are worth having (docs/experiments.md): one
# seed of the comparison, one of the precision check, the precision check's other seeds (its `sac`
# seeds serve the comparison too), the comparison's, then the ablations. Each
# `make experiment` skips what reports/experiments/ holds, so a campaign cut off by the end of a
# session goes on where it stopped; commit reports/experiments/ after each run.
BUDGET ?= 100000
COMPARISON := NAME=comparison CONFIGS=sac$(comma)vilta-x2$(comma)vilta$(comma)cat STEPS=$(BUDGET) EPISODES=20
PRECISION_CHECK := NAME=precision CONFIGS=sac$(comma)sac-bf16 STEPS=$(BUDGET) EPISODES=20 MAPS=town-a
ABLATIONS := NAME=ablations CONFIGS=vilta-x2$(comma)vilta-no-pp$(comma)vilta-no-fr$(comma)vilta-generate$(comma)vilta-x4$(comma)vilta$(comma)vilta-x16 STEPS=$(BUDGET) EPISODES=20
campaign: setup
	$(MAKE) --no-print-directory experiment $(COMPARISON) SEEDS=1
	$(MAKE) --no-print-directory experiment $(PRECISION_CHECK) SEEDS=1
	$(MAKE) --no-print-directory experiment $(PRECISION_CHECK) SEEDS=3
	$(MAKE) --no-print-directory experiment $(COMPARISON) SEEDS=3
	$(MAKE) --no-print-directory experiment $(ABLATIONS) SEEDS=1

# Does a trained run drive? Its checkpoints and final policy on town-a's evaluation routes, written
# under reports/learning/<run>/ ready to commit (services/learning.py).
learning: setup
	$(PY) -m services.learning --run $(RUN) $(if $(EVERY),--every $(EVERY)) $(if $(EPISODES),--episodes $(EPISODES)) \
		$(if $(TRAFFIC),--traffic $(TRAFFIC))

# The compose files in real containers (needs a Docker engine; not part of `make test`): builds the
# image, runs the stack on one host, then remote actors from a second project (tests/compose/).
# UID/GID exported (bash keeps UID unexported): the remote check runs with them, the one-host check
# without, as a plain `docker compose up` does; both check that runs/ is written as the caller.
# ONLY=stack or ONLY=remote runs one check.
# Docker Swarm: the compose file rendered as a stack file (services/up/swarm.py, with
# docker-compose.swarm.yml) and deployed; the actors scale with `docker service scale vilta_actor=N`
# while the run trains, `docker stack rm vilta` ends it (docs/deploy.md, "Docker Swarm").
swarm-up: setup
	mkdir -p runs && $(PY) -m services.up.swarm -f docker-compose.yml -f docker-compose.swarm.yml -o runs/stack.yml
	docker stack deploy -c runs/stack.yml $(or $(STACK),vilta)

compose-test: setup
	env UID=$$(id -u) GID=$$(id -g) $(PY) -m tests.compose $(if $(ONLY),--only $(ONLY))

clean:
	rm -rf $(VENV) bench .pytest_cache .ruff_cache
