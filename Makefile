# Two set-up commands (README): `make run` and `make test`. Both work from a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: run test install system-test-deps lint bench

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[test]'
	touch $@

install: $(VENV)/.installed

# Installs everything and starts the dashboard on the built-in simulator. Until the dashboard
# exists it runs the thesis study of Section 3.4 (exact-model law with null-space control) and
# writes its time series and figures to out/ch3-emk-nullspace/.
run: install
	$(VENV)/bin/teletune run ch3-emk-nullspace

# Test-only system packages (Debian): chromium for the browser tests, gcc for the stand-in libHD.
system-test-deps:
	bash scripts/install-test-system-packages.sh

# Installs everything, including the test-only system packages, and runs the whole suite.
test: install system-test-deps
	$(PY) -m pytest

lint: install
	$(VENV)/bin/ruff check robots controllers sim scenarios server teletune tests benchmarks examples
	$(VENV)/bin/mypy

bench: install
	$(PY) benchmarks/plant_step.py
	$(PY) benchmarks/ch3_study.py
	$(PY) benchmarks/teleop_law.py
