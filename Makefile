# The two commands a fresh machine needs: `make run` and `make test`.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements/dev.txt

OLDEST := .venv-mujoco-oldest

.PHONY: install run test test-mujoco-oldest lint check-lock lock clean

install: $(STAMP)

# Exactly the lock's versions (pip, setuptools and the CPU torch wheel on this machine's disk
# included), then the project itself without resolving anything more; `pip check` proves the
# lock is complete.
$(STAMP): $(LOCK) pyproject.toml scripts/apt-deps.sh
	bash scripts/apt-deps.sh
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet -r $(LOCK)
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/pip check
	touch $(STAMP)

run: $(STAMP)
	MUJOCO_GL=egl $(BIN)/rnd3qn train --stage 2

# The 30 slowest tests are listed at the end: the suite's budget is about 15 minutes.
test: $(STAMP)
	MUJOCO_GL=egl $(BIN)/python -m pytest --durations=30

# The rendering tests on the oldest MuJoCo admitted: a venv of its own holding only that MuJoCo,
# with .venv's packages behind it.
test-mujoco-oldest: $(STAMP) requirements/mujoco-oldest.txt
	rm -rf $(OLDEST)
	$(PY) -m venv $(OLDEST)
	$(OLDEST)/bin/pip install --quiet --no-deps -r requirements/mujoco-oldest.txt
	echo "import site; site.addsitedir('$$($(BIN)/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')')" \
		> "$$($(OLDEST)/bin/python -c 'import sysconfig; print(sysconfig.get_path("purelib"))')/zz-main-venv.pth"
	$(OLDEST)/bin/python -c "import mujoco; assert mujoco.__version__ == '4.0.1', mujoco.__version__"
	MUJOCO_GL=egl $(OLDEST)/bin/python -m pytest -p no:cacheprovider tests/simulator/test_render.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The venv holds the lock's versions and nothing else.
check-lock: $(STAMP)
	$(BIN)/pip freeze --all --exclude-editable | grep -v '^#' | diff -u <(grep -v '^#' $(LOCK)) -

# Re-resolve requirements/dev.txt and requirements/robot.txt from pyproject.toml's ranges; then
# `make clean test` and commit the lock with the change that needed it.
lock:
	PY=$(PY) bash scripts/lock.sh

clean:
	rm -rf $(VENV) $(OLDEST) runs
