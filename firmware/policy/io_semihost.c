/* io.h on a Cortex-M target under a debugger or QEMU: ARM semihosting (BKPT 0xAB). */
#include <stdint.h>

#include "io.h"

#define SYS_OPEN 0x01
#define SYS_WRITE0 0x04
#define SYS_READ 0x06
#define SYS_SEEK 0x0A
#define SYS_EXIT_EXTENDED 0x20
#define ADP_STOPPED_APPLICATION_EXIT 0x20026

static int semihost(int op, const void *arg) {
    register int r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

static size_t length(const char *s) {
    size_t n = 0;
    while (s[n])
        n++;
    return n;
}

int io_open(const char *path) {
    uintptr_t block[3] = {(uintptr_t)path, 1 /* "rb" */, length(path)};
    return semihost(SYS_OPEN, block);
}

int io_read(int fd, void *buf, size_t n) {
    uintptr_t block[3] = {(uintptr_t)fd, (uintptr_t)buf, n};
    return semihost(SYS_READ, block) == 0 ? 0 : -1; /* returns the bytes not read */
}

int io_seek(int fd, long offset) {
    uintptr_t block[2] = {(uintptr_t)fd, (uintptr_t)offset};
    return semihost(SYS_SEEK, block) == 0 ? 0 : -1;
}

void io_print(const char *s) { semihost(SYS_WRITE0, s); }

void io_exit(int code) {
    uintptr_t block[2] = {ADP_STOPPED_APPLICATION_EXIT, (uintptr_t)code};
    semihost(SYS_EXIT_EXTENDED, block);
    for (;;) {
    }
}

__attribute__((noinline)) void bench_mark(void) { __asm__ volatile("" ::: "memory"); }
