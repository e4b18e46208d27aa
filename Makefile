# DASIP studio: `make run` serves the app, `make test` runs the whole suite.
# Both create .venv and install what they need when it is missing (a fresh clone has nothing).

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# pytest-xdist: one worker per core; a test file stays on one worker (its module fixtures are built once)
PYTEST_ARGS ?= -n 2 --dist loadfile

# Tests and CI: one thread per process (the machine is shared), nothing from a model hub,
# MuJoCo renders offscreen through OSMesa on machines without a GPU.
TEST_ENV := OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1 \
            MUJOCO_GL=$${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=$${PYOPENGL_PLATFORM:-osmesa} \
            TOKENIZERS_PARALLELISM=false PYTHONHASHSEED=0

.PHONY: run test lint bench-experts clean-venv sysdeps

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

# Stamps: reinstall when pyproject.toml changes.
$(VENV)/.stamp-run: pyproject.toml | $(BIN)/python
	$(PIP) install -q -e '.[lift]'
	touch $@

$(VENV)/.stamp-test: pyproject.toml | $(BIN)/python
	$(PIP) install -q -e '.[lift,test]'
	touch $@ $(VENV)/.stamp-run

# System packages the tests use: Debian's Chromium (Playwright drives it; never `playwright install`)
# and OSMesa for MuJoCo's offscreen rendering.
sysdeps:
	@missing=""; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	ldconfig -p 2>/dev/null | grep -q libOSMesa || missing="$$missing libosmesa6"; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get install -y -q $$missing >/dev/null || { $$SUDO apt-get update -q >/dev/null && $$SUDO apt-get install -y -q $$missing >/dev/null; } \
	    || { echo "could not install$$missing (needed by the browser and Lift tests)"; exit 1; }; \
	fi

run: $(VENV)/.stamp-run
	$(BIN)/dasip serve

# ruff, then the import contracts of pyproject.toml (layers, no cycles; docs/design.md "Layers")
lint: $(VENV)/.stamp-test
	$(BIN)/ruff check app policy classifiers tests bench migrations
	$(BIN)/lint-imports

test: $(VENV)/.stamp-test sysdeps lint
	@set +e; $(TEST_ENV) $(BIN)/python -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: that is a failure here"; exit 1; fi; exit $$rc

clean-venv:
	rm -rf $(VENV)
