# Two commands for a fresh clone: `make run` and `make test`.
# Both create .venv on first use and are idempotent.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
FUZZ_STAMP := $(VENV)/.fuzz-installed

.PHONY: run test test-all bench timing setup clean test-vcan vm-packages rt-packages sil pil fuzz fuzz-campaign fuzz-coverage soak

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

run: $(STAMP)
	$(BIN)/press run

# the fast tier: tests/<package>/, no child processes (tests/conftest.py)
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# both tiers: the fast one and tests/system/ (multi-process runs); every
# property test with its full example count (hypothesis profile ci); the
# fuzz extra too, for the campaign test's coverage-guided engine
test-all: $(STAMP) $(FUZZ_STAMP)
	$(BIN)/python -m pytest -q --hypothesis-profile=ci

# fuzzing (not part of `make test`): every target of fuzz/targets.py, one
# process each, FUZZ_INPUTS inputs (default 1e6), niced; results in
# runs/fuzz/<target>/stats.json, findings in runs/fuzz/<target>/crashes/
# (copy them to tests/fuzz_corpus/<target>/: the fast tier replays them)
FUZZ_INPUTS  ?= 1000000
FUZZ_ENGINE  ?= atheris
FUZZ_TARGETS ?= $(shell $(BIN)/python -m fuzz list 2>/dev/null)

$(FUZZ_STAMP): pyproject.toml $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[dev,fuzz]'
	@touch $(FUZZ_STAMP)

fuzz: $(FUZZ_STAMP)
	@for t in $(FUZZ_TARGETS); do \
	  nice -n 10 $(BIN)/python -m fuzz run $$t --inputs $(FUZZ_INPUTS) --engine $(FUZZ_ENGINE) || exit 1; \
	done
	$(BIN)/python -m fuzz summary

# every target to FUZZ_INPUTS inputs in FUZZ_JOBS niced child processes at once,
# resumable (run it again to go on); runs/fuzz-campaign/summary.json
FUZZ_JOBS    ?= 2
fuzz-campaign: $(FUZZ_STAMP)
	$(BIN)/python -m fuzz campaign $(FUZZ_TARGETS) --inputs $(FUZZ_INPUTS) --engine $(FUZZ_ENGINE) \
	  --jobs $(FUZZ_JOBS) --nice 19

# coverage of the firmware node and the parsers over the fuzzers' corpora
fuzz-coverage: $(FUZZ_STAMP)
	$(BIN)/python -m coverage erase
	@for t in $(FUZZ_TARGETS); do \
	  test -d runs/fuzz/$$t/corpus && $(BIN)/python -m coverage run -a -m fuzz replay $$t runs/fuzz/$$t/corpus; \
	done; true
	$(BIN)/python -m coverage report --include='firmware/*,bus/hub.py,bus/socketcand_protocol.py,bus/ipc.py,bus/e2e.py,bus/inject/*,core/*,rig/scenario.py,plant/node.py,plant/amplifier.py'

# the soak (default 1 h): SOAK_ARGS="--duration 600 --seed 5"
soak: $(STAMP)
	nice -n 10 $(BIN)/press soak $(SOAK_ARGS)

bench: $(STAMP)
	$(BIN)/python -m benchmarks

# real-time timing sweep (10..60 r/min, 10 cycles each, on press_ipc and the
# hub): runs/timing-*/timing.txt; cyclictest (Debian rt-tests) runs beside
# every speed to tell host stalls from the emulator's own misses
timing: $(STAMP) rt-packages
	$(BIN)/press timing

# cyclictest for press timing and tests/system/test_hostlat_probe.py
rt-packages:
	@command -v cyclictest >/dev/null || $(MAKE) --no-print-directory vm-packages VM_PKGS=rt-tests

# The vcan suite (tests/vcan): the nodes on a real SocketCAN vcan0.  This
# machine has no AF_CAN, so by default it runs in a QEMU guest with the stock
# Debian kernel (vm/guest.py; TCG, ~5 s to boot, 2 vCPUs: lockstep ~1.6x and
# the real-time cycle ~2.5x faster than 1); VM=0 runs it directly on
# a host that has vcan0.  Installs the Debian packages it needs when missing.
VM        ?= 1
VM_SMP    ?= 2
# the guest is emulated (TCG): the suite takes ~8 min on a quiet host, more
# when the host is busy; the guest is killed after VM_TIMEOUT seconds
VM_TIMEOUT ?= 1800
VM_PKGS   := qemu-system-x86 linux-image-amd64 busybox-static can-utils
VCAN_TESTS := $(BIN)/python -m pytest -q --durations=5 tests/vcan
VCAN_ENV  := VCAN_FIGURES=.cache/vcan-figures.json

test-vcan: $(STAMP)
ifeq ($(VM),0)
	@command -v candump >/dev/null && command -v cansend >/dev/null && command -v cangen >/dev/null \
	  || $(MAKE) --no-print-directory vm-packages VM_PKGS=can-utils
	$(VCAN_ENV) $(VCAN_TESTS)
else
	@$(MAKE) --no-print-directory vm-packages
	$(VCAN_ENV) $(BIN)/python vm/guest.py run --smp $(VM_SMP) --timeout $(VM_TIMEOUT) -- $(VCAN_TESTS)
endif

# Software in the loop: the C port of the ISR (firmware/c/, fw_isr.h is the
# contract) built for the host (gcc -O2, and -fsanitize=address,undefined)
# and compared bit for bit with the Python firmware: vectors, golden trace,
# full-state lockstep on hypothesis sequences (also in the sanitizer build),
# bad input, and a lockstep `press run --impl c` whose bus.log matches the
# Python firmware's.  FW_C_IMPL=DIR runs the same checks (and `make pil`)
# on your own implementation of fw_isr.h (README: "The controller in C").
SIL_PKGS := gcc libc6-dev make
PIL_PKGS := gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm valgrind

sil: $(STAMP)
	@$(MAKE) --no-print-directory vm-packages VM_PKGS="$(SIL_PKGS)"
	$(BIN)/python -m pytest -q -p no:cacheprovider tests/firmware/test_c_isr.py tests/firmware/test_c_node_feed.py \
	  tests/system/test_c_run.py

# Processor in the loop: the same C for a Cortex-M4 (arm-none-eabi-gcc), run
# under qemu-system-arm -M mps2-an386 over the vectors (bit-exact), with the
# report: sizes, worst stack, instructions per ISR call (target and host
# callgrind) and the budget at 168 MHz (build/c/pil/report.txt).
pil: $(STAMP)
	@$(MAKE) --no-print-directory vm-packages VM_PKGS="$(PIL_PKGS)"
	$(BIN)/python -m firmware.pil

vm-packages:
	@missing=$$(for p in $(VM_PKGS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" != 0 ]; then echo "make: install (as root):" $$missing; exit 2; fi; \
	  echo "make: installing" $$missing; \
	  export DEBIAN_FRONTEND=noninteractive; \
	  apt-get update -q && apt-get install -y -q --no-install-recommends $$missing; \
	fi

clean:
	rm -rf $(VENV) out runs .pytest_cache .hypothesis
