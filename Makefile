# Set-up and everyday targets. `make demo` and `make test` work from a clean clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench soak clean chromium

$(STAMP): pyproject.toml clients/ros_bridge/pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# the robot bridge is its own distribution; after the server so an older install's script does not shadow it
	$(BIN)/python -m pip install --quiet -e './clients/ros_bridge[ros]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/veriros demo

# Tests run in TEST_WORKERS processes (pytest-xdist; much of the suite's time is spent starting and waiting on
# other processes, so two workers use both cores of a small machine); TEST_WORKERS=0 runs them in this one.
# Whole files go to one worker (loadfile): a module's shared server then starts once, not once per worker.
TEST_WORKERS ?= 2

test: $(STAMP) chromium
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# The dashboard's browser tests drive Debian's chromium (tests/ui); install it where missing and possible,
# else those tests skip and say so.
chromium:
	@command -v chromium >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || \
	  echo "chromium could not be installed: the dashboard browser tests (tests/ui) will skip"

# Fault and load runs against a real `veriros serve` (tests/soak, not part of `make test`). Bounded: the load
# test runs VERIROS_SOAK_SECONDS (default 60), each fault run VERIROS_SOAK_KILLS SIGKILLs (default 3).
soak: $(STAMP)
	VERIROS_SOAK=1 $(BIN)/python -m pytest -q -s tests/soak

lint: $(STAMP)
	$(BIN)/ruff check app clients migrations bench tests
	$(BIN)/mypy app

bench: $(STAMP)
	$(BIN)/python -m bench

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis
