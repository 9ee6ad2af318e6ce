/* io.h on a host: stdio. */
#define _POSIX_C_SOURCE 200809L
#include <stdio.h>
#include <stdlib.h>

#include "io.h"

static FILE *files[4];

int io_open(const char *path) {
    for (int i = 0; i < 4; i++) {
        if (files[i] == NULL) {
            files[i] = fopen(path, "rb");
            return files[i] == NULL ? -1 : i;
        }
    }
    return -1;
}

int io_read(int fd, void *buf, size_t n) { return fread(buf, 1, n, files[fd]) == n ? 0 : -1; }

int io_seek(int fd, long offset) { return fseek(files[fd], offset, SEEK_SET); }

void io_print(const char *s) { fputs(s, stdout); }

void io_exit(int code) {
    fflush(stdout);
    exit(code);
}

void bench_mark(void) {}
