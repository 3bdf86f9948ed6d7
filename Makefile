# spine-nav: two commands set everything up on a fresh machine: `make demo`, `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv system-deps test-deps slicer-deps apt-packages test test-serial test-fast lint format demo bench mutate clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	@# setuptools' editable build says "Editable installation." every time: informational only.
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/pip install --quiet -e ".[dev]"
	@touch $(STAMP)

# Debian packages: running needs libusb (open3d); the tests also render in Chromium.
RUN_PACKAGES := libusb-1.0-0
TEST_PACKAGES := chromium
system-deps:
	@$(MAKE) --no-print-directory apt-packages PACKAGES="$(RUN_PACKAGES)"

test-deps:
	@$(MAKE) --no-print-directory apt-packages PACKAGES="$(TEST_PACKAGES)"

# 3D Slicer's own readers and writers (slicer-core, ~1 GB with its VTK) for the
# interoperability tests, in a venv of their own cached under ~/.cache/spine-nav (created once;
# when the index has no slicer-core this says so and those tests skip, naming the reason).
slicer-deps: venv
	$(BIN)/python tests/slicer_env.py

apt-packages:
	@missing=""; for p in $(PACKAGES); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing system packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else \
	    echo "missing system packages; run: sudo apt-get install -y$$missing"; exit 1; \
	  fi; \
	fi

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# Both cores (pytest-xdist): a file's tests stay in one worker, in order (module fixtures are
# built once, test_hostile's report runs after its probes); the longest files are handed out
# first (tests/conftest.py LONGEST_FIRST) and the long tests named in tests/conftest.py SPREAD
# go to either worker. `make test-serial` runs everything in one process.
XDIST := -n 2 --dist loadfile --no-loadscope-reorder
test: venv test-deps slicer-deps lint
	$(BIN)/python -m pytest -q $(XDIST)

test-serial: venv test-deps slicer-deps lint
	$(BIN)/python -m pytest -q

# The edit-test loop: the tests without the end-to-end ones (demo, studies, the browser, the
# Dask cluster, live sessions on real sockets, killed processes), on both cores as `make test`.
test-fast: venv lint
	$(BIN)/python -m pytest -q -m "not slow" $(XDIST)

# --overwrite: a previous demo's out/ is replaced (never a folder of anything else).
demo: venv
	$(BIN)/spine-nav demo --overwrite

bench: venv
	$(BIN)/python -m benchmarks

# Mutation testing of the safety code (pyproject's [tool.mutmut]: the interlocks, the live
# watchdog, registration's refusals, the output guards) against the fast tests covering it;
# prints the score, then each surviving mutant (`mutmut show NAME` gives its diff).
mutate: venv
	rm -rf mutants
	-$(BIN)/mutmut run --max-children 2
	$(BIN)/mutmut results

clean:
	rm -rf $(VENV) out .pytest_cache mutants build *.egg-info
