/* ARM MPS2 AN386 (Cortex-M4F): 4 MB ZBT SSRAM1 for code at 0, 4 MB SSRAM2/3 for data. */
MEMORY {
    FLASH (rx) : ORIGIN = 0x00000000, LENGTH = 4M
    RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 4M
}
INCLUDE cortex_m.ld
