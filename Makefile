# Two set-up commands (README): `make run` and `make test`. Both work from a fresh clone.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
TEST_JOBS ?= $(shell [ "$$(nproc 2>/dev/null || echo 1)" -ge 2 ] && echo 2 || echo 1)

# Python writes the byte code of what it imports (site-packages and the project) the first time,
# even where the environment says PYTHONDONTWRITEBYTECODE=1 (this machine's image does): without
# it every process of the dashboard, the CLI and the suite compiles some 750 modules from source
# again, 4.7 s each time here. An empty value means "write" to Python.
export PYTHONDONTWRITEBYTECODE :=

.PHONY: run test install system-test-deps lint bench fuzz docs

# What the dashboard needs (the test-only packages come with `make test`)
# (the compiler's packages first, then the default study's kernels compile while the rest installs)
$(VENV)/.installed: pyproject.toml scripts/install.sh
	bash scripts/install.sh $(PYTHON) $(VENV)
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed pyproject.toml
	$(PY) -m pip install --no-compile -e '.[test]'
	touch $@

# Every kernel compiled into the cache (teletune precompile), again after an edit of their sources
KERNEL_SOURCES := $(wildcard robots/*.py controllers/*.py sim/*.py server/*.py server/*/*.py */generated/*.py server/*/generated/*.py)
$(VENV)/.compiled: $(VENV)/.installed $(KERNEL_SOURCES)
	$(VENV)/bin/teletune precompile
	touch $@

install: $(VENV)/.installed-test $(VENV)/.compiled

# Installs what the dashboard needs and starts it on the built-in simulator (`teletune serve`):
# it prints the landing page's URL (http://127.0.0.1:8000/) and the 3D view's
# (http://127.0.0.1:8080) at once, and compiles every built-in scenario's kernels in the
# background (--precompile: progress in /api/health); a study started before they are done
# compiles what it needs itself.
SERVE_ARGS ?=
run: $(VENV)/.installed
	$(VENV)/bin/teletune serve --precompile $(SERVE_ARGS)

# Test-only system packages (Debian): chromium for the browser tests, gcc for the stand-in libHD.
system-test-deps:
	bash scripts/install-test-system-packages.sh

# Installs everything, including the test-only system packages, and runs the whole suite.
# The suite runs in two pytest-xdist workers (one on a single core): the modules that time a
# realtime loop, a server, the C servo or a browser page in one of them, one after the other
# (the "realtime" group of tests/conftest.py), everything else in the other, and in the first
# once its group is done. The docs site (--strict) and the lint (ruff, mypy) run beside it at
# nice 19, on the cycles the suite leaves idle (it keeps the two cores about two-thirds busy),
# so that CI checks them too; their output follows the suite's. Every step always runs; any
# failing fails the target.
test: $(VENV)/.installed-test $(VENV)/.compiled system-test-deps
	@rm -f $(VENV)/.docs.rc $(VENV)/.lint.rc
	@nice -n 19 sh -c '$(MAKE) --no-print-directory docs > $(VENV)/.docs.log 2>&1; echo $$? > $(VENV)/.docs.rc' & \
	nice -n 19 sh -c '$(MAKE) --no-print-directory lint > $(VENV)/.lint.log 2>&1; echo $$? > $(VENV)/.lint.rc' & \
	$(PY) -m pytest -n $(TEST_JOBS) --dist loadgroup; a=$$?; \
	wait; cat $(VENV)/.docs.log $(VENV)/.lint.log; \
	c=$$(cat $(VENV)/.docs.rc 2>/dev/null || echo 1); d=$$(cat $(VENV)/.lint.rc 2>/dev/null || echo 1); \
	echo "make test: suite exit $$a, docs exit $$c, lint exit $$d"; \
	test $$a -eq 0 -a $$c -eq 0 -a $$d -eq 0

# The documentation site (docs/, mkdocs.yml) into site/; --strict: a broken link or reference
# fails the build (make test runs it, so CI does). The equations page must be current.
docs: $(VENV)/.installed-test
	$(PY) scripts/equations.py --check
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

lint: install
	$(VENV)/bin/ruff check robots controllers sim scenarios server teletune tests benchmarks examples
	$(VENV)/bin/mypy

bench: install
	$(PY) benchmarks/plant_step.py
	$(PY) benchmarks/ch3_study.py
	$(PY) benchmarks/teleop_law.py

# A longer schemathesis run with random seeds against a server of its own (not in CI):
# FUZZ_EXAMPLES per operation, FUZZ_ROUNDS rounds.
FUZZ_EXAMPLES ?= 200
FUZZ_ROUNDS ?= 5
fuzz: install
	$(PY) scripts/fuzz.py --examples $(FUZZ_EXAMPLES) --rounds $(FUZZ_ROUNDS)
