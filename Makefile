# `make demo`: set up .venv, then the main job: Meta-World experts -> lerobot-train (tiny CR) -> lerobot-eval.
# `make test`: set up .venv and .venv-libero, run the test suite in the first and the LIBERO tests
# in the second (CPU, offline). LIBERO-PRO's MuJoCo (>= 3.12) excludes gym-aloha's (< 3.9), so
# the `libero` extra lives in a venv of its own; `make test-libero` runs only that part.
PYTHON ?= $(shell command -v python3.12 2>/dev/null || echo python)
VENV := .venv
BIN := $(VENV)/bin
LIBERO_VENV := .venv-libero
LIBERO_BIN := $(LIBERO_VENV)/bin
LIBERO_TESTS := tests/test_libero_env.py

.PHONY: setup setup-libero demo test test-libero

$(BIN)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else "LeRobot 0.6 needs Python >= 3.12: run with PYTHON=/path/to/python3.12")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test]"
	touch $@

$(LIBERO_BIN)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else "LeRobot 0.6 needs Python >= 3.12: run with PYTHON=/path/to/python3.12")'
	$(PYTHON) -m venv $(LIBERO_VENV)
	$(LIBERO_BIN)/pip install -q --upgrade pip
	$(LIBERO_BIN)/pip install -q -e ".[libero]" "pytest>=8"
	touch $@

setup: $(BIN)/.installed

setup-libero: $(LIBERO_BIN)/.installed

demo: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m examples.metaworld_main --out outputs/metaworld

test: setup test-libero
	$(BIN)/python -m pytest -q

test-libero: setup-libero
	$(LIBERO_BIN)/python -m pytest -q $(LIBERO_TESTS)
