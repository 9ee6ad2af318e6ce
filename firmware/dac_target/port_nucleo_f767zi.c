/* Microcontroller port of the DAC target: ST NUCLEO-F767ZI (STM32F767ZI, Cortex-M7 at
 * 216 MHz, on-board 100 Mbit Ethernet with a LAN8742A PHY) driving a TI DAC8564 (four 16-bit
 * channels on one SPI bus, one per actuator amplifier input) on SPI1. Board notes and the
 * wiring: docs/embedded.md.
 *
 * Timing: TIM2 (32-bit, 108 MHz) counts the DAC clock; its compare interrupt fires at each
 * cycle start (the rising phase of the 330 Hz drive), where the core latches and the sync goes
 * out. The waveform itself, V(t) = V_amp / sqrt(2) * sqrt(sin(2 pi f t) + 1), is written to the
 * DAC8564 from a 64-point table by TIM6 at 64 x 330 Hz, scaled by the latched amplitudes.
 * Network: the UDP stack (lwIP's raw API from STM32CubeF7, not part of this file) calls
 * dac_port_on_datagram() from its receive callback and provides dac_port_send_sync(); weak
 * stand-ins are given here so that the port compiles on its own.
 */
#include <stdint.h>

#include "dac_core.h"

#define TIM2_BASE 0x40000000u
#define TIM6_BASE 0x40001000u
#define SPI1_BASE 0x40013000u
#define GPIOA_BASE 0x40020000u
#define REG(base, off) (*(volatile uint32_t *)((base) + (off)))
#define TIM_SR 0x10u
#define TIM_CNT 0x24u
#define TIM_CCR1 0x34u
#define SPI_SR 0x08u
#define SPI_DR 0x0Cu
#define GPIO_BSRR 0x18u
#define SYNC_PIN 4u /* PA4: the DAC8564's /SYNC */
#define TIMER_HZ 108000000.0
#define WAVE_POINTS 64
#define FULL_SCALE_V 2500.0 /* amplifier output (V) at DAC full scale */

static dac_core dac;
static uint32_t cycle_ticks; /* TIM2 ticks per cycle */
static uint32_t wave_index;
/* sqrt(sin(2 pi i / 64) + 1) / sqrt(2), in units of 1/65535 */
static uint16_t wave[WAVE_POINTS];

__attribute__((weak)) void dac_port_send_sync(const uint8_t *msg, uint32_t len) {
    (void)msg;
    (void)len;
}

static double dac_time(void) { return (double)REG(TIM2_BASE, TIM_CNT) / TIMER_HZ; }

/* the UDP receive callback's entry: one datagram, stamped now */
void dac_port_on_datagram(const uint8_t *buf, uint32_t len) {
    int changed;
    dac_on_datagram(&dac, buf, len, dac_time(), &changed);
}

static void spi_write24(uint32_t word) {
    REG(GPIOA_BASE, GPIO_BSRR) = 1u << (SYNC_PIN + 16); /* /SYNC low */
    for (int i = 2; i >= 0; i--) {
        while (!(REG(SPI1_BASE, SPI_SR) & 2u)) { /* TXE */
        }
        *(volatile uint8_t *)(SPI1_BASE + SPI_DR) = (uint8_t)(word >> (8 * i));
    }
    while (REG(SPI1_BASE, SPI_SR) & 0x80u) { /* BSY */
    }
    REG(GPIOA_BASE, GPIO_BSRR) = 1u << SYNC_PIN;
}

/* TIM2 compare: a cycle starts */
void TIM2_IRQHandler(void) {
    REG(TIM2_BASE, TIM_SR) = 0;
    int changed;
    uint8_t msg[DAC_MAX_MESSAGE];
    int64_t k = dac_start_cycle(&dac, &changed);
    uint32_t n = (uint32_t)dac_encode_sync(&dac, k, msg, sizeof msg);
    REG(TIM2_BASE, TIM_CCR1) += cycle_ticks;
    wave_index = 0; /* the rising phase starts with the cycle */
    dac_port_send_sync(msg, n);
}

/* TIM6 update: the next waveform point on all four channels */
void TIM6_DAC_IRQHandler(void) {
    REG(TIM6_BASE, TIM_SR) = 0;
    uint32_t w = wave[wave_index++ % WAVE_POINTS];
    for (uint32_t ch = 0; ch < DAC_CHANNELS; ch++) {
        double a = dac.amplitudes[ch] / FULL_SCALE_V;
        uint32_t code = (uint32_t)(a * (double)w);
        /* DAC8564: load-and-update channel ch (bits 21-20: 01, bits 18-17: channel) */
        spi_write24((1u << 20) | (ch << 17) | (code & 0xFFFFu));
    }
}

/* start-up after the clocks, GPIO, SPI1, TIM2/TIM6 and the Ethernet are configured */
int dac_port_init(const dac_config *cfg, const uint16_t *wave_table) {
    if (dac_init(&dac, cfg, dac_time()))
        return -1;
    for (int i = 0; i < WAVE_POINTS; i++)
        wave[i] = wave_table[i];
    cycle_ticks = (uint32_t)(cfg->period * TIMER_HZ + 0.5);
    REG(TIM2_BASE, TIM_CCR1) = (uint32_t)(dac_next_cycle_time(&dac) * TIMER_HZ);
    return 0;
}
