/* The harness's input and output: stdio on the host, ARM semihosting on a target. */
#ifndef POLICY_IO_H
#define POLICY_IO_H

#include <stddef.h>

int io_open(const char *path);                /* a handle >= 0, or -1 */
int io_read(int fd, void *buf, size_t n);     /* 0 when all n bytes were read */
int io_seek(int fd, long offset);             /* 0 on success */
void io_print(const char *s);
void io_exit(int code);
void bench_mark(void);                        /* a call whose address the counter looks for */

#endif
