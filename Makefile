# `make demo`: set up .venv, then the main job: Meta-World experts -> lerobot-train (tiny CR) -> lerobot-eval.
# `make test`: set up .venv and run the test suite (CPU, offline).
PYTHON ?= $(shell command -v python3.12 2>/dev/null || echo python)
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test

$(BIN)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else "LeRobot 0.6 needs Python >= 3.12: run with PYTHON=/path/to/python3.12")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[test]"
	touch $@

setup: $(BIN)/.installed

demo: setup
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python examples/metaworld_main.py --out outputs/metaworld

test: setup
	$(BIN)/python -m pytest -q
