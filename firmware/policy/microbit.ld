/* BBC micro:bit, nRF51822 (Cortex-M0, no FPU): 256 KB flash, 16 KB RAM. */
MEMORY {
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 256K
    RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 16K
}
INCLUDE cortex_m.ld
