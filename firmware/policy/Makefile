# Check harness of a policy exported by `rtmpc export-c` (this directory is copied beside
# the generated policy_data.{h,c} and the recorded flight flight.bin).
#   make check       host run, Cortex-M4F and Cortex-M0 builds run under QEMU, instruction
#                    counts, then one JSON line (build/report.json)
#   make check-host  the host run alone (no cross tools)
#   make lib         build/host/libpolicy.so (policy_f32, policy_q15) for ctypes
# Cross tools: arm-none-eabi-gcc, libnewlib-arm-none-eabi (libm), qemu-system-arm (Debian).
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
QEMU ?= qemu-system-arm
B := build
WARN := -std=c99 -O2 -Wall -Wextra -Wpedantic -Wdouble-promotion -Wshadow -Werror
POLICY := policy_f32.c policy_q15.c policy_data.c
HEADERS := policy.h policy_data.h io.h
M4_FLAGS := -mcpu=cortex-m4 -mthumb -mfpu=fpv4-sp-d16 -mfloat-abi=hard
M0_FLAGS := -mcpu=cortex-m0 -mthumb -mfloat-abi=soft
M4_BOARD := mps2-an386
M0_BOARD := microbit
M4_LD := mps2_an386.ld
M0_LD := microbit.ld
ARM_CFLAGS := $(WARN) -ffunction-sections -fdata-sections -fno-math-errno
ARM_LDFLAGS := -L. -nostartfiles --specs=nosys.specs -Wl,--gc-sections -lm
# the semihosting console (the harness's output) goes to the file OUT
QEMU_RUN = -display none -serial none -monitor none -chardev file,id=semi,path=$(1) \
	-semihosting-config enable=on,target=native,chardev=semi

.PHONY: check check-host host lib tools clean

check-host: $(B)/host.json

host: $(B)/host/harness

lib: $(B)/host/libpolicy.so

$(B)/host/harness: harness.c io_host.c $(POLICY) $(HEADERS)
	mkdir -p $(@D)
	$(CC) $(WARN) -DPLATFORM_HOST -DVARIANT_F32 -DVARIANT_Q15 -o $@ harness.c io_host.c \
		$(POLICY) -lm

$(B)/host/libpolicy.so: $(POLICY) $(HEADERS)
	mkdir -p $(@D)
	$(CC) $(WARN) -fPIC -shared -o $@ $(POLICY) -lm

$(B)/host.json: $(B)/host/harness flight.bin
	$(B)/host/harness flight.bin > $@.tmp || { cat $@.tmp; exit 1; }
	mv $@.tmp $@
	cat $@

tools:
	@command -v $(ARM_CC) >/dev/null && command -v $(QEMU) >/dev/null || { \
		echo "arm-none-eabi-gcc or qemu-system-arm missing: run 'make firmware-tools' in" \
		     "the repository (apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi" \
		     "qemu-system-arm)"; exit 1; }

# images: MODE (check, count) x VARIANT (f32, q15) x CORE (m4, m0)
define IMAGE
$(B)/$(1)_$(2)_$(3).elf: harness.c io_semihost.c startup.c $(POLICY) $(HEADERS) \
		$($(4)_LD) cortex_m.ld | tools
	mkdir -p $(B)
	$(ARM_CC) $($(4)_FLAGS) $(ARM_CFLAGS) -DPLATFORM=\"$(3)\" -DVARIANT_$(5) $(6) \
		-T $($(4)_LD) -o $$@ harness.c io_semihost.c startup.c $(POLICY) $(ARM_LDFLAGS)
endef
$(foreach v,f32 q15,$(foreach c,m4 m0,$(eval $(call IMAGE,check,$(v),$(c),$(shell echo $(c) | tr a-z A-Z),$(shell echo $(v) | tr a-z A-Z),))))
$(foreach v,f32 q15,$(foreach c,m4 m0,$(eval $(call IMAGE,count,$(v),$(c),$(shell echo $(c) | tr a-z A-Z),$(shell echo $(v) | tr a-z A-Z),-DHARNESS_COUNT))))

$(B)/check_%_m4.json: $(B)/check_%_m4.elf flight.bin
	timeout 600 $(QEMU) -M $(M4_BOARD) $(call QEMU_RUN,$@.tmp) -kernel $< || { cat $@.tmp; exit 1; }
	mv $@.tmp $@
	cat $@

$(B)/check_%_m0.json: $(B)/check_%_m0.elf flight.bin
	timeout 600 $(QEMU) -M $(M0_BOARD) $(call QEMU_RUN,$@.tmp) -kernel $< || { cat $@.tmp; exit 1; }
	mv $@.tmp $@
	cat $@

$(B)/count_%_m4.json: $(B)/count_%_m4.elf flight.bin count.sh
	sh count.sh $(M4_BOARD) $< > $@.tmp
	mv $@.tmp $@
	cat $@

$(B)/count_%_m0.json: $(B)/count_%_m0.elf flight.bin count.sh
	sh count.sh $(M0_BOARD) $< > $@.tmp
	mv $@.tmp $@
	cat $@

RESULTS := $(B)/host.json $(foreach c,m4 m0,$(foreach v,f32 q15,$(B)/check_$(v)_$(c).json \
	$(B)/count_$(v)_$(c).json))

check: $(RESULTS) report.sh policy.json
	sh report.sh $(B) > $(B)/report.json
	cat $(B)/report.json

clean:
	rm -rf $(B)
