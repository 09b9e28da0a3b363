# The two commands a fresh machine needs: `make run` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install run test lint clean

install: $(STAMP)

# torch is pinned first so that pip takes the CPU wheel on this machine's disk instead of a
# multi-GB CUDA build; the project's own `torch>=2.13` is then already satisfied.
$(STAMP): pyproject.toml scripts/apt-deps.sh
	bash scripts/apt-deps.sh
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	MUJOCO_GL=egl $(BIN)/rnd3qn train --stage 2

test: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) runs
