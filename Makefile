# Two entry points do all set-up on a fresh machine: `make demo` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all bench clean browser

$(STAMP): pyproject.toml
	@if [ "$$(id -u)" = "0" ] && ! ldconfig -p | grep -q libusb-1.0; then \
		echo "installing Debian package libusb-1.0-0 (needed by open3d)"; \
		(apt-get update -qq && apt-get install -y -qq libusb-1.0-0) || echo "warning: could not install libusb-1.0-0"; \
	fi
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) on PATH"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "torch==2.13.0"
	$(BIN)/pip install -q -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

# Headless Chromium renders the HTML report in the tests (screenshots, WebGL viewer). Only `make test` installs
# it (as root, like libusb-1.0-0, and only when it is missing): the demo never opens a browser. With CI=true the
# browser tests fail, not skip, when it is still missing.
browser:
	@if [ "$$(id -u)" = "0" ] && ! command -v chromium >/dev/null 2>&1; then \
		echo "installing Debian package chromium: the HTML report tests render pages in a headless browser"; \
		(apt-get update -qq && apt-get install -y -qq chromium) || echo "warning: could not install chromium"; \
	fi

demo: $(STAMP)
	$(BIN)/gem3d-bench demo --out demo_out

# `make test` leaves out the tests marked slow (the README walkthrough, the Ray cluster, long trainings) unless
# CI=true: CI runs everything (.ci/run sets it), and so does `make test-all`. The 10 slowest are listed.
# Both run on TEST_WORKERS pytest-xdist workers (default 2, CI's cores); `TEST_WORKERS=0` is one process. A
# test module (or a group of modules sharing a fixture, tests/conftest.py) is one work unit, heaviest first.
SLOW := $(if $(filter true 1,$(CI)),,-m "not slow")
TEST_WORKERS ?= 2
XDIST := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder)
test: $(STAMP) browser
	$(BIN)/python -m pytest -q -p no:cacheprovider --durations=10 $(XDIST) $(SLOW) tests

test-all: $(STAMP) browser
	$(BIN)/python -m pytest -q -p no:cacheprovider --durations=10 $(XDIST) tests

bench: $(STAMP)
	for f in bench/*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf demo_out build *.egg-info
