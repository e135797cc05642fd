# Set-up is part of every target: a fresh machine needs only python3 (>= 3.11).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: demo test bench reliability lint derive clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check gimbal_rt drive_emulator protocol tests
	$(BIN)/mypy

test: lint
	$(BIN)/python -m pytest -q tests --ignore=tests/bench

bench: $(STAMP)
	$(BIN)/python -m pytest -q -s tests/bench --benchmark-columns=min,median,mean,max,rounds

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
