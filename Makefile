# gspl: the two commands a new user runs are `make test` and `make up`.
VENV    ?= .venv
PY      := $(VENV)/bin/python
GSPL    := $(VENV)/bin/gspl
STAMP   := $(VENV)/.installed
RUN     ?= local
ACTORS  ?= 2
PRESET  ?= cpu
SEED    ?= 0
UP_FLAGS ?=
TEST_WORKERS ?= 2

.PHONY: install test lint smoke up down bench gpu-check clean

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

# Two workers: the tests that start real processes run one at a time on one of them
# (tests/conftest.py), the rest wherever a worker is free.
test: install
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadgroup

lint: install
	$(VENV)/bin/ruff check common services tests

smoke: install
	$(PY) -m pytest tests/test_cluster_smoke.py

# The whole distributed run on this machine (embedded Zenoh peers, no router or Docker):
# it stops by itself at run.stop_at_success or the env-step budget, after a final evaluation; Ctrl-C or
# `make down` stops it earlier. UP_FLAGS=--no-tui prints a line every few seconds instead.
# --resume: the first `make up` starts runs/$(RUN)/, `make up` again carries it on (a
# finished run says so and changes nothing); `gspl up --overwrite` starts it again.
# The GPU node check (at most 8 minutes): learner, replay feeding a CUDA learner, and
# `gspl up --preset gpu` on Λ1 until 90% success; one JSON file, never overwritten unasked.
GPU_CHECK_OUT ?= gpu-check.json
gpu-check: install
	$(GSPL) bench gpu-check --out $(GPU_CHECK_OUT)

up: install
	$(GSPL) up --run $(RUN) --actors $(ACTORS) --preset $(PRESET) --seed $(SEED) --resume $(UP_FLAGS)

down: install
	$(GSPL) down --run $(RUN)

bench: install
	$(GSPL) bench wire

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
