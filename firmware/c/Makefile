# Build of the C controller (fw_isr.h is the contract).  Driven by the top
# level `make sil` / `make pil` and by firmware/c_isr.py (which runs
# `make -C firmware/c host`); everything goes to $(BUILD) (gitignored).
#
#   host      build/c/host/libfw.so and the vector runner fw_run (gcc, -O2)
#   asan      build/c/asan/libfw.so, the same with -fsanitize=address,undefined
#   arm       build/c/arm/fw_run.elf for the Cortex-M4 (mps2-an386 under QEMU)
#
# The frame pack/unpack code is generated from config/press.dbc by
# `cantools generate_c_source` into $(BUILD)/gen at build time (never
# committed).  Our sources are compiled with -mgeneral-regs-only on the host
# (any floating-point use is a compile error); the generated file keeps
# cantools' unused double range helpers, which the linker drops on the target
# (--gc-sections; fw_run.elf is checked for soft-float helpers).

# IMPL: the directory of the controller's sources, by default this one.  A
# firmware engineer's own implementation of the contract is every *.c in
# IMPL (its own fw_isr.h / fw_fixed.h there take precedence over these);
# fw_run.c and pil/ (the runner and the board) always come from here.
ROOT    := $(abspath ../..)
HERE    := $(abspath .)
IMPL    ?= $(HERE)
override IMPL := $(abspath $(IMPL))
BUILD   ?= $(ROOT)/build/c
PYTHON  ?= $(ROOT)/.venv/bin/python
DBC     ?= $(ROOT)/config/press.dbc
GEN     := $(BUILD)/gen
SRCS    := $(notdir $(filter-out %/fw_run.c,$(wildcard $(IMPL)/*.c)))
HDRS    := $(wildcard $(IMPL)/*.h) $(wildcard $(HERE)/*.h)
INC     := -I$(IMPL) -I$(HERE) -I$(GEN)
HOSTCC  ?= gcc
CSTD    := -std=c99 -Wall -Wextra -Werror -O2
HOSTFP  := -mgeneral-regs-only
ARMCC   ?= arm-none-eabi-gcc
ARMFLAGS := -mcpu=cortex-m4 -mthumb -mfloat-abi=soft -O2 -std=c99 -Wall -Wextra -Werror \
            -ffunction-sections -fdata-sections -fstack-usage -fcallgraph-info=su
SAN     := -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g

.PHONY: host asan arm gen clean
host: $(BUILD)/host/libfw.so $(BUILD)/host/fw_run
asan: $(BUILD)/asan/libfw.so
arm: $(BUILD)/arm/fw_run.elf
gen: $(GEN)/press.c

$(GEN)/press.c $(GEN)/press.h: $(DBC)
	@mkdir -p $(GEN)
	$(PYTHON) -m cantools generate_c_source --no-floating-point-numbers --node Controller $(DBC) -o $(GEN) >/dev/null

$(BUILD)/host/%.o: $(IMPL)/%.c $(HDRS) $(GEN)/press.h
	@mkdir -p $(@D)
	$(HOSTCC) $(CSTD) $(HOSTFP) -fPIC $(INC) -c $< -o $@
$(BUILD)/host/press.o: $(GEN)/press.c
	@mkdir -p $(@D)
	$(HOSTCC) $(CSTD) -fPIC -c $< -o $@
$(BUILD)/host/libfw.so: $(SRCS:%.c=$(BUILD)/host/%.o) $(BUILD)/host/press.o
	$(HOSTCC) -shared -o $@ $^
$(BUILD)/host/fw_run: $(HERE)/fw_run.c $(SRCS:%.c=$(BUILD)/host/%.o) $(BUILD)/host/press.o
	$(HOSTCC) $(CSTD) -g $(INC) -o $@ $^

$(BUILD)/asan/%.o: $(IMPL)/%.c $(HDRS) $(GEN)/press.h
	@mkdir -p $(@D)
	$(HOSTCC) $(CSTD) $(SAN) -fPIC $(INC) -c $< -o $@
$(BUILD)/asan/press.o: $(GEN)/press.c
	@mkdir -p $(@D)
	$(HOSTCC) $(CSTD) $(SAN) -fPIC -c $< -o $@
$(BUILD)/asan/libfw.so: $(SRCS:%.c=$(BUILD)/asan/%.o) $(BUILD)/asan/press.o
	$(HOSTCC) $(SAN) -shared -o $@ $^

$(BUILD)/arm/%.o: $(IMPL)/%.c $(HDRS) $(GEN)/press.h
	@mkdir -p $(@D)
	$(ARMCC) $(ARMFLAGS) $(INC) -c $< -o $@
$(BUILD)/arm/press.o: $(GEN)/press.c
	@mkdir -p $(@D)
	$(ARMCC) $(ARMFLAGS) -c $< -o $@
$(BUILD)/arm/fw_run.o: $(HERE)/fw_run.c $(HDRS) $(GEN)/press.h
	@mkdir -p $(@D)
	$(ARMCC) $(ARMFLAGS) -DFW_TARGET $(INC) -c $< -o $@
$(BUILD)/arm/startup.o: pil/startup.c
	@mkdir -p $(@D)
	$(ARMCC) $(ARMFLAGS) -c $< -o $@
$(BUILD)/arm/fw_run.elf: $(BUILD)/arm/fw_run.o $(BUILD)/arm/startup.o $(SRCS:%.c=$(BUILD)/arm/%.o) $(BUILD)/arm/press.o pil/mps2_an386.ld
	$(ARMCC) -mcpu=cortex-m4 -mthumb -mfloat-abi=soft --specs=nano.specs --specs=rdimon.specs \
	  -T pil/mps2_an386.ld -Wl,--gc-sections -Wl,-Map=$(BUILD)/arm/fw_run.map -o $@ \
	  $(filter %.o,$^)

clean:
	rm -rf $(BUILD)
