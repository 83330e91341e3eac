# Two commands for a fresh clone: `make run` and `make test`.
# Both create .venv on first use and are idempotent.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test bench timing setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

run: $(STAMP)
	$(BIN)/press run

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/python -m benchmarks

# real-time timing sweep (10..60 r/min, 10 cycles each, ~3 min): runs/timing-*/timing.txt
timing: $(STAMP)
	$(BIN)/press timing

clean:
	rm -rf $(VENV) out runs .pytest_cache .hypothesis
