# The policy harness (harness/main.c over an exported policy's c/ directory), built for the host
# and for a Cortex-M4F run under QEMU (mps2-an386), and the processor-in-the-loop firmware
# (pil/pil.c) for the same board. GNU make; see README.md.
#
#   make host POLICY_DIR=OUT/c                    -> build/host/harness
#   make m4   POLICY_DIR=OUT/c EPISODE=episode.h  -> build/m4/harness.elf, .map; .su/.ci per object
#   make qemu POLICY_DIR=OUT/c EPISODE=episode.h  runs the elf; fails unless it exits 0
#   make size POLICY_DIR=OUT/c EPISODE=episode.h  arm-none-eabi-size of the elf and policy objects
#   make pil  POLICY_DIR=OUT/c                    -> build/pil/pil.elf, .map: the PIL firmware
#                                                    (driven by cdrloa.export.pil.PilTarget)
#   make clean
#
# POLICY_DIR: the c/ directory `cdrloa export` wrote (cdrloa_policy.[ch], cdrloa_policy_config.h,
# cdrloa_qnet_<hash>.c). EPISODE: a header from cdrloa.export.recording.episode_header, built
# into the target image. BUILD_DIR (default: build/ next to this file) holds every output; the
# flags, POLICY_DIR and EPISODE in use are stamped there, so changing them rebuilds.
# Every target image is refused at link time when its worst call chain needs more stack than
# the reservation (image_footprint.py check-stack; STACK_CHECK=0 skips the check).
# Other knobs: HOST_CC, HOST_CFLAGS, CROSS (tool prefix), M4_CFLAGS, STACK_SIZE / HEAP_SIZE
# (bytes; default: the linker script's 16 KiB / 8 KiB), QEMU, QEMU_TIMEOUT (s), PIL_LANES
# (policy states in the PIL image, default 64), PIL_CFLAGS (extra flags for pil.c only: the
# test hooks), PYTHON (runs the stack check; standard library only).

KIT := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
BUILD_DIR ?= $(KIT)/build
POLICY_DIR ?=
EPISODE ?=

HOST_CC ?= cc
HOST_CFLAGS ?= -O2
CROSS ?= arm-none-eabi-
M4_CC := $(CROSS)gcc
M4_SIZE := $(CROSS)size
M4_CFLAGS ?= -O2
STACK_SIZE ?=
HEAP_SIZE ?=
QEMU ?= qemu-system-arm
QEMU_TIMEOUT ?= 60
PIL_LANES ?= 64
PIL_CFLAGS ?=
STACK_CHECK ?= 1
PYTHON ?= python3

WARN := -std=c99 -Wall -Wextra -Werror
M4_ARCH := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16
M4_ALL_CFLAGS = $(M4_ARCH) $(WARN) $(M4_CFLAGS) -ffunction-sections -fdata-sections \
                -fstack-usage -fcallgraph-info=su
M4_LDSCRIPT := $(KIT)/m4/mps2_an386.ld
M4_LDFLAGS = $(M4_ARCH) --specs=nano.specs --specs=rdimon.specs -nostartfiles -T $(M4_LDSCRIPT) \
             -Wl,--gc-sections \
             $(if $(STACK_SIZE),-Xlinker --defsym=__stack_size__=$(STACK_SIZE)) \
             $(if $(HEAP_SIZE),-Xlinker --defsym=__heap_size__=$(HEAP_SIZE))
QEMU_FLAGS := -M mps2-an386 -nographic -semihosting-config enable=on,target=native

HOST_DIR := $(BUILD_DIR)/host
M4_DIR := $(BUILD_DIR)/m4
PIL_DIR := $(BUILD_DIR)/pil
HOST_BIN := $(HOST_DIR)/harness
M4_ELF := $(M4_DIR)/harness.elf
PIL_ELF := $(PIL_DIR)/pil.elf
STACK_TOOL := $(KIT)/image_footprint.py

POLICY := $(patsubst %/,%,$(abspath $(POLICY_DIR)))
NETWORK_SRC := $(wildcard $(POLICY)/cdrloa_qnet_*.c)
POLICY_SRCS := $(POLICY)/cdrloa_policy.c $(NETWORK_SRC)
POLICY_NAMES := $(notdir $(POLICY_SRCS:.c=.o))
EPISODE_ABS := $(abspath $(EPISODE))

.PHONY: help host m4 qemu size pil clean FORCE
.DEFAULT_GOAL := help

help:
	@sed -n '1,/^$$/s/^# \{0,1\}//p' $(KIT)/Makefile

# ---- checks, only for the goals that need them ------------------------------------------------
NEEDS_POLICY := $(filter host m4 qemu size pil,$(MAKECMDGOALS))
NEEDS_EPISODE := $(filter m4 qemu size,$(MAKECMDGOALS))
ifneq ($(NEEDS_POLICY),)
ifeq ($(strip $(POLICY_DIR)),)
$(error POLICY_DIR is not set: give the c/ directory of an export, e.g. POLICY_DIR=out/c)
endif
ifeq ($(wildcard $(POLICY)/cdrloa_policy_config.h),)
$(error POLICY_DIR=$(POLICY_DIR) has no cdrloa_policy_config.h: not the c/ directory of an export)
endif
ifneq ($(words $(NETWORK_SRC)),1)
$(error POLICY_DIR=$(POLICY_DIR) must hold one cdrloa_qnet_*.c, has: $(or $(NETWORK_SRC),none))
endif
endif
ifneq ($(NEEDS_EPISODE),)
ifeq ($(strip $(EPISODE)),)
$(error EPISODE is not set: give a header from cdrloa.export.recording.episode_header)
endif
ifeq ($(wildcard $(EPISODE_ABS)),)
$(error EPISODE=$(EPISODE): no such file)
endif
endif

# A stamp holding what an output depends on beyond file times; rewritten only when that changes.
define stamp
	@mkdir -p $(@D)
	@printf '%s\n' '$(1)' > $@.new
	@if cmp -s $@.new $@; then rm -f $@.new; else mv -f $@.new $@; fi
endef

# Links $(1) (objects) into $@ with map file $(2), then refuses the image (deletes it, fails)
# when its worst call chain needs more stack than the linker script reserves.
define link_checked
	$(M4_CC) $(M4_LDFLAGS) -Wl,-Map=$(2) $(1) -lm -o $@
	$(if $(filter 0,$(STACK_CHECK)),@echo "stack check skipped (STACK_CHECK=0)",\
	@$(PYTHON) $(STACK_TOOL) check-stack $@ --ci $(@D) || { rm -f $@; exit 1; })
endef

# ---- host -------------------------------------------------------------------------------------
HOST_OBJS := $(addprefix $(HOST_DIR)/policy/,$(POLICY_NAMES)) $(HOST_DIR)/main.o

host: $(HOST_BIN)

$(HOST_DIR)/config.stamp: FORCE
	$(call stamp,$(HOST_CC) $(WARN) $(HOST_CFLAGS) $(POLICY))

$(HOST_DIR)/policy/%.o: $(POLICY)/%.c $(HOST_DIR)/config.stamp
	@mkdir -p $(@D)
	$(HOST_CC) $(WARN) $(HOST_CFLAGS) -I$(POLICY) -MMD -MP -c $< -o $@

$(HOST_DIR)/main.o: $(KIT)/harness/main.c $(HOST_DIR)/config.stamp
	@mkdir -p $(@D)
	$(HOST_CC) $(WARN) $(HOST_CFLAGS) -I$(POLICY) -MMD -MP -c $< -o $@

$(HOST_BIN): $(HOST_OBJS)
	$(HOST_CC) $(HOST_CFLAGS) $^ -lm -o $@

# ---- Cortex-M4F (QEMU mps2-an386) -------------------------------------------------------------
M4_OBJS := $(addprefix $(M4_DIR)/policy/,$(POLICY_NAMES)) $(M4_DIR)/main.o $(M4_DIR)/startup.o

m4: $(M4_ELF)

$(M4_DIR)/config.stamp: FORCE
	$(call stamp,$(M4_CC) $(M4_ALL_CFLAGS) $(M4_LDFLAGS) $(POLICY) $(EPISODE_ABS) $(STACK_CHECK))

$(M4_DIR)/policy/%.o: $(POLICY)/%.c $(M4_DIR)/config.stamp
	@mkdir -p $(@D)
	$(M4_CC) $(M4_ALL_CFLAGS) -I$(POLICY) -MMD -MP -c $< -o $@

$(M4_DIR)/main.o: $(KIT)/harness/main.c $(M4_DIR)/config.stamp
	@mkdir -p $(@D)
	$(M4_CC) $(M4_ALL_CFLAGS) -I$(POLICY) -I$(KIT)/m4 -DCDRLOA_EMBEDDED_EPISODE \
	    -include $(EPISODE_ABS) -MMD -MP -c $< -o $@

$(M4_DIR)/startup.o: $(KIT)/m4/startup.c $(M4_DIR)/config.stamp
	@mkdir -p $(@D)
	$(M4_CC) $(M4_ALL_CFLAGS) -MMD -MP -c $< -o $@

$(M4_ELF): $(M4_OBJS) $(M4_LDSCRIPT) $(STACK_TOOL)
	$(call link_checked,$(M4_OBJS),$(M4_DIR)/harness.map)

qemu: $(M4_ELF)
	@echo "timeout $(QEMU_TIMEOUT) $(QEMU) $(QEMU_FLAGS) -kernel $(M4_ELF)"
	@timeout $(QEMU_TIMEOUT) $(QEMU) $(QEMU_FLAGS) -kernel $(M4_ELF) </dev/null; rc=$$?; \
	if [ $$rc -eq 124 ]; then echo "qemu: no exit within $(QEMU_TIMEOUT) s (QEMU_TIMEOUT)"; fi; \
	echo "qemu: exit code $$rc"; exit $$rc

size: $(M4_ELF)
	$(M4_SIZE) $(M4_ELF) $(addprefix $(M4_DIR)/policy/,$(POLICY_NAMES))
	$(M4_SIZE) -A -d $(M4_ELF)

# ---- processor-in-the-loop firmware (same board; protocol: README.md) -------------------------
PIL_OBJS := $(addprefix $(PIL_DIR)/policy/,$(POLICY_NAMES)) $(PIL_DIR)/pil.o $(PIL_DIR)/startup.o
PIL_DEFS := -DCDRLOA_PIL_LANES=$(PIL_LANES) $(PIL_CFLAGS)

pil: $(PIL_ELF)

$(PIL_DIR)/config.stamp: FORCE
	$(call stamp,$(M4_CC) $(M4_ALL_CFLAGS) $(M4_LDFLAGS) $(POLICY) $(PIL_DEFS) $(STACK_CHECK))

$(PIL_DIR)/policy/%.o: $(POLICY)/%.c $(PIL_DIR)/config.stamp
	@mkdir -p $(@D)
	$(M4_CC) $(M4_ALL_CFLAGS) -I$(POLICY) -MMD -MP -c $< -o $@

$(PIL_DIR)/pil.o: $(KIT)/pil/pil.c $(PIL_DIR)/config.stamp
	@mkdir -p $(@D)
	$(M4_CC) $(M4_ALL_CFLAGS) -I$(POLICY) -I$(KIT)/m4 $(PIL_DEFS) -MMD -MP -c $< -o $@

$(PIL_DIR)/startup.o: $(KIT)/m4/startup.c $(PIL_DIR)/config.stamp
	@mkdir -p $(@D)
	$(M4_CC) $(M4_ALL_CFLAGS) -MMD -MP -c $< -o $@

$(PIL_ELF): $(PIL_OBJS) $(M4_LDSCRIPT) $(STACK_TOOL)
	$(call link_checked,$(PIL_OBJS),$(PIL_DIR)/pil.map)

clean:
	rm -rf $(BUILD_DIR)

-include $(wildcard $(HOST_DIR)/*.d $(HOST_DIR)/policy/*.d $(M4_DIR)/*.d $(M4_DIR)/policy/*.d \
                    $(PIL_DIR)/*.d $(PIL_DIR)/policy/*.d)
