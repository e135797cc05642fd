# Set-up is part of every target: a fresh machine needs only python3 (>= 3.11).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: demo test bench soak reliability lint derive clean chromium

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check gimbal_rt drive_emulator protocol tests
	$(BIN)/mypy

test: lint chromium
	$(BIN)/python -m pytest -q tests --ignore=tests/bench

# Debian's Chromium renders the HTML report in a test (headless, loopback only): installed here
# where it is missing and we are root, as a fresh machine needs; otherwise the test says so.
chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "make: installing Debian's chromium for the report test (apt-get)"; \
	    apt-get update -qq >/dev/null && apt-get install -y -qq chromium >/dev/null && \
	      echo "make: chromium installed: $$(command -v chromium)" || \
	      echo "make: could not install chromium (the report screenshot test will say so)"; \
	  else \
	    echo "make: chromium missing and not root: sudo apt-get install -y chromium"; \
	  fi; }

# GIMBAL_BENCH_REGRESSION=spin|no_fifo|gil_5ms|guard_off|tpdo_short puts a known regression back
# in the service benchmark's harness (tests/bench/regression.py), GIMBAL_BENCH_PARTS=main,...
# runs only some of its parts: to see a timing budget fail.
bench: $(STAMP)
	$(BIN)/python -m pytest -q -s tests/bench --benchmark-columns=min,median,mean,max,rounds

# The soak (tests/bench/soak.py, as root; not part of bench): SOAK_S seconds, 1 hour by default.
soak: $(STAMP)
	$(BIN)/python tests/bench/soak.py

# The fault campaign (tests/reliability/README.md): prints its table, writes out/reliability.
reliability: $(STAMP)
	$(BIN)/python -m tests.reliability.campaign --out $(OUT)/reliability

demo: $(STAMP)
	$(BIN)/gimbal-rt demo --out $(OUT)/demo

# Regenerates gimbal_rt/model/_generated.py from the Lagrange derivation (sympy).
derive: $(STAMP)
	$(BIN)/python -m gimbal_rt.model.derive --write

clean:
	rm -rf $(VENV) $(OUT) .mypy_cache .ruff_cache
