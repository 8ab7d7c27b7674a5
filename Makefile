# CrowdGrasp: `make demo` runs the whole platform, `make test` runs every test. Both install what is missing.

PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
FRONTEND_STAMP := frontend/node_modules/.installed
PYTEST_ARGS ?=

.PHONY: demo test test-fast lint bench install system-deps frontend services clean help

help:
	@echo "make demo   - install, build the frontend, run the platform (embedded default)"
	@echo "make test   - install, then run the static checks and every test (SQLite and PostgreSQL, Redis, Chromium)"
	@echo "make lint   - ruff and mypy over the Python code (configured in pyproject.toml)"
	@echo "make bench  - print the perception, robot-bridge and load benchmark figures"

$(PY):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON)"; exit 1; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -e '.[test,ros2]'
	touch $@

install: system-deps $(STAMP)

# Debian packages: Open3D needs libusb; the browser tests drive Debian's Chromium.
system-deps:
	@missing=""; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing="$$missing libusb-1.0-0"; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(FRONTEND_STAMP): frontend/package.json frontend/package-lock.json
	cd frontend && npm ci --no-audit --no-fund --loglevel=error
	touch $@

frontend: $(FRONTEND_STAMP)
	cd frontend && npm run --silent build

# The tests use the real PostgreSQL and Redis at 127.0.0.1; start them if this machine has them stopped.
services:
	@pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null || { \
	  echo "starting PostgreSQL"; pg_ctlcluster --skip-systemctl-redirect $$(ls /etc/postgresql) main start; }
	@redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 || { \
	  echo "starting Redis"; redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no; }
	@for i in $$(seq 1 30); do pg_isready -q -h 127.0.0.1 -p 5432 && break; sleep 1; done

# DEMO_STUDY=N: once the platform is up, three bot participants run an N-minute simulated study on it
DEMO_STUDY ?= 0
demo: install frontend
	$(VENV)/bin/crowdgrasp serve --demo-study $(DEMO_STUDY)

# Static checks first: an undefined name or a type error fails the build before any test runs.
lint: $(STAMP)
	$(VENV)/bin/ruff check backend worker robot_bridge crowdgrasp bench tests
	$(VENV)/bin/mypy

test: install frontend services lint
	$(PY) -m pytest -q -ra --durations=25 $(PYTEST_ARGS)

# The quick loop while developing: everything except the slow end-to-end tests.
test-fast: install services
	$(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

bench: install services
	$(PY) -m backend.bench
	$(PY) -m backend.bench_hostile
	$(PY) -m worker.bench
	$(PY) -m worker.bench_index
	$(PY) -m worker.bench_build
	$(PY) -m bench.grasp_eval
	$(PY) -m robot_bridge.bench
	$(PY) -m tests.e2e.bench_teleop
	$(PY) -m backend.bench_load --plot docs/img/load-latency.png

clean:
	rm -rf $(VENV) frontend/node_modules frontend/dist var
