# DAC target firmware (docs/embedded.md): the portable core, its POSIX port (host C
# compiler) and the microcontroller port (arm-none-eabi-gcc, compile only).
#   make          build/dac_target (POSIX)
#   make mcu      build/nucleo_f767zi.o: the core and the board port for a Cortex-M7
CC ?= cc
ARM_CC ?= arm-none-eabi-gcc
WARN := -std=c99 -O2 -Wall -Wextra -Wpedantic -Wshadow -Wdouble-promotion -Werror
B := build
MCU_FLAGS := -mcpu=cortex-m7 -mthumb -mfpu=fpv5-d16 -mfloat-abi=hard -ffreestanding

.PHONY: all mcu clean
all: $(B)/dac_target

$(B)/dac_target: dac_core.c dac_auth.c dac_posix.c dac_core.h dac_auth.h
	mkdir -p $(B)
	$(CC) $(WARN) -o $@ dac_core.c dac_auth.c dac_posix.c

mcu: $(B)/nucleo_f767zi.o

$(B)/nucleo_f767zi.o: dac_core.c dac_auth.c dac_core.h dac_auth.h port_nucleo_f767zi.c
	mkdir -p $(B)
	$(ARM_CC) $(MCU_FLAGS) $(WARN) -c -o $(B)/dac_core_m7.o dac_core.c
	$(ARM_CC) $(MCU_FLAGS) $(WARN) -c -o $(B)/dac_auth_m7.o dac_auth.c
	$(ARM_CC) $(MCU_FLAGS) $(WARN) -c -o $(B)/port_m7.o port_nucleo_f767zi.c
	arm-none-eabi-ld -r -o $@ $(B)/dac_core_m7.o $(B)/dac_auth_m7.o $(B)/port_m7.o

clean:
	rm -rf $(B)
