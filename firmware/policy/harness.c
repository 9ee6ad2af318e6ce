/* Check harness of an exported policy: runs the C on the recorded flight (flight.bin) and
 * compares with the Python runtime's outputs recorded beside the inputs.
 *
 * flight.bin: "RTMPCIO1", uint32 rows, uint32 columns (20), then rows of 20 float64 (little
 * endian): x (14: p, v, q, omega, t) as the runtime took them, u (3), omega_nn (3).
 * float32: error relative to the largest |value| of that output over the flight; it must be
 * within F32_REL_BOUND. q15: absolute error of u in units of the policy's output std (the
 * network's own output scale), within Q15_ABS_BOUND, and of omega_nn in rad/s.
 * Built with HARNESS_COUNT, it runs COUNT_SAMPLES samples spread over the flight, each
 * between two bench_mark() calls (followed by an empty pair, the calls' own cost), for an
 * instruction counter that watches bench_mark's address.
 */
#include <stdint.h>
#include <string.h>

#include "io.h"
#include "policy.h"
#include "policy_data.h"

#define COLS 20
#define HEADER 16
#define F32_REL_BOUND 1e-5
#define Q15_ABS_BOUND 0.01
#define COUNT_SAMPLES 4

#ifndef PLATFORM
#define PLATFORM "host"
#endif

#if defined(__GNUC__)
#define HELPER static __attribute__((unused)) /* not every build uses every helper */
#else
#define HELPER static
#endif

HELPER char *put(char *p, const char *s) {
    while (*s)
        *p++ = *s++;
    return p;
}

/* v with 7 significant digits, as a JSON number */
HELPER char *put_num(char *p, double v) {
    if (v != v)
        return put(p, "null");
    if (v < 0) {
        *p++ = '-';
        v = -v;
    }
    if (v == 0.0)
        return put(p, "0");
    int e = 0;
    while (v >= 10.0) {
        v /= 10.0;
        e++;
    }
    while (v < 1.0) {
        v *= 10.0;
        e--;
    }
    long m = (long)(v * 1e6 + 0.5);
    if (m >= 10000000L) {
        m /= 10;
        e++;
    }
    char d[7];
    for (int i = 6; i >= 0; i--) {
        d[i] = (char)('0' + m % 10);
        m /= 10;
    }
    *p++ = d[0];
    *p++ = '.';
    for (int i = 1; i < 7; i++)
        *p++ = d[i];
    *p++ = 'e';
    *p++ = e < 0 ? '-' : '+';
    if (e < 0)
        e = -e;
    *p++ = (char)('0' + e / 10);
    *p++ = (char)('0' + e % 10);
    return p;
}

HELPER char *put_int(char *p, long v) {
    char d[20];
    int n = 0;
    if (v < 0) {
        *p++ = '-';
        v = -v;
    }
    do {
        d[n++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    while (n)
        *p++ = d[--n];
    return p;
}

HELPER double absd(double v) { return v < 0 ? -v : v; }

HELPER int32_t fixed(double v, double scale) {
    double s = v * scale;
    if (s >= 2147483647.0)
        return INT32_MAX;
    if (s <= -2147483648.0)
        return INT32_MIN;
    return (int32_t)(s + (s >= 0 ? 0.5 : -0.5));
}

HELPER double pow2(int q) {
    double v = 1.0;
    for (; q > 0; q--)
        v *= 2.0;
    for (; q < 0; q++)
        v *= 0.5;
    return v;
}

HELPER void to_fixed(const double *row, int32_t *xq) {
    for (int k = 0; k < 6; k++)
        xq[k] = fixed(row[k], pow2(POLICY_Q_P));
    for (int k = 6; k < 10; k++)
        xq[k] = fixed(row[k], pow2(POLICY_Q_QUAT));
    for (int k = 10; k < 13; k++)
        xq[k] = fixed(row[k], pow2(POLICY_Q_OMEGA));
    xq[13] = fixed(row[13], 1e6);
}

static int read_header(int fd, uint32_t *rows) {
    unsigned char h[HEADER];
    uint32_t cols;
    if (io_read(fd, h, HEADER) || memcmp(h, "RTMPCIO1", 8))
        return -1;
    memcpy(rows, h + 8, 4);
    memcpy(&cols, h + 12, 4);
    return cols == COLS && *rows > 0 ? 0 : -1;
}

#ifdef HARNESS_COUNT
static int count(int fd, uint32_t rows) {
    double row[COLS];
    for (int i = 0; i < COUNT_SAMPLES; i++) {
        long r = (long)((rows - 1) * (uint64_t)i / (COUNT_SAMPLES - 1));
        if (io_seek(fd, HEADER + r * (long)sizeof row) || io_read(fd, row, sizeof row))
            return 1;
#ifdef VARIANT_F32
        float x[14], u[3], w[3];
        for (int k = 0; k < 14; k++)
            x[k] = (float)row[k];
        bench_mark();
        policy_f32(x, u, w);
        bench_mark();
#else
        int32_t x[14], u[3], w[3];
        to_fixed(row, x);
        bench_mark();
        policy_q15(x, u, w);
        bench_mark();
#endif
        bench_mark();
        bench_mark();
    }
    io_print("counted\n");
    return 0;
}
#endif

#ifndef HARNESS_COUNT
static int check(int fd, uint32_t rows) {
    double row[COLS];
    double du_f[3] = {0}, dw_f[3] = {0}, peak_u[3] = {0}, peak_w[3] = {0};
    double du_q[3] = {0}, dw_q = 0;
    (void)du_f;
    (void)dw_f;
    (void)du_q;
    (void)dw_q;
    for (uint32_t r = 0; r < rows; r++) {
        if (io_read(fd, row, sizeof row))
            return 1;
        const double *u_py = row + 14, *w_py = row + 17;
        for (int k = 0; k < 3; k++) {
            if (absd(u_py[k]) > peak_u[k])
                peak_u[k] = absd(u_py[k]);
            if (absd(w_py[k]) > peak_w[k])
                peak_w[k] = absd(w_py[k]);
        }
#ifdef VARIANT_F32
        float x[14], u[3], w[3];
        for (int k = 0; k < 14; k++)
            x[k] = (float)row[k];
        policy_f32(x, u, w);
        for (int k = 0; k < 3; k++) {
            if (absd((double)u[k] - u_py[k]) > du_f[k])
                du_f[k] = absd((double)u[k] - u_py[k]);
            if (absd((double)w[k] - w_py[k]) > dw_f[k])
                dw_f[k] = absd((double)w[k] - w_py[k]);
        }
#endif
#ifdef VARIANT_Q15
        int32_t xq[14], uq[3], wq[3];
        to_fixed(row, xq);
        policy_q15(xq, uq, wq);
        for (int k = 0; k < 3; k++) {
            double e = absd((double)uq[k] * pow2(-policy_q_u[k]) - u_py[k]) / (double)pd_out_std[k];
            if (e > du_q[k])
                du_q[k] = e;
            double ew = absd((double)wq[k] * pow2(-POLICY_Q_OMEGA) - w_py[k]);
            if (ew > dw_q)
                dw_q = ew;
        }
#endif
    }
    int bad = 0;
    char line[512], *p;
#ifdef VARIANT_F32
    double rel = 0, rel_w = 0;
    for (int k = 0; k < 3; k++) {
        double e = peak_u[k] > 0 ? du_f[k] / peak_u[k] : du_f[k];
        double ew = peak_w[k] > 0 ? dw_f[k] / peak_w[k] : dw_f[k];
        rel = e > rel ? e : rel;
        rel_w = ew > rel_w ? ew : rel_w;
    }
    p = put(line, "{\"platform\": \"" PLATFORM "\", \"variant\": \"f32\", \"samples\": ");
    p = put_int(p, (long)rows);
    p = put_num(put(p, ", \"max_rel_err\": "), rel);
    p = put_num(put(p, ", \"max_rel_err_omega_nn\": "), rel_w);
    p = put_num(put(p, ", \"bound\": "), F32_REL_BOUND);
    p = put(p, "}\n");
    *p = 0;
    io_print(line);
    bad |= !(rel <= F32_REL_BOUND && rel_w <= F32_REL_BOUND);
#endif
#ifdef VARIANT_Q15
    double ab = 0;
    for (int k = 0; k < 3; k++)
        ab = du_q[k] > ab ? du_q[k] : ab;
    p = put(line, "{\"platform\": \"" PLATFORM "\", \"variant\": \"q15\", \"samples\": ");
    p = put_int(p, (long)rows);
    p = put_num(put(p, ", \"max_abs_err\": "), ab);
    p = put_num(put(p, ", \"max_abs_err_F\": "), du_q[0]);
    p = put_num(put(p, ", \"max_abs_err_tau_x\": "), du_q[1]);
    p = put_num(put(p, ", \"max_abs_err_tau_y\": "), du_q[2]);
    p = put_num(put(p, ", \"max_abs_err_omega_nn_rad_s\": "), dw_q);
    p = put_num(put(p, ", \"bound\": "), Q15_ABS_BOUND);
    p = put(p, "}\n");
    *p = 0;
    io_print(line);
    bad |= !(ab <= Q15_ABS_BOUND);
#endif
    if (bad)
        io_print("error beyond the bound\n");
    return bad ? 2 : 0;
}
#endif

static int run(const char *path) {
    uint32_t rows;
    int fd = io_open(path);
    if (fd < 0 || read_header(fd, &rows)) {
        io_print("cannot read the recorded flight\n");
        return 1;
    }
#ifdef HARNESS_COUNT
    return count(fd, rows);
#else
    return check(fd, rows);
#endif
}

#ifdef PLATFORM_HOST
int main(int argc, char **argv) { return run(argc > 1 ? argv[1] : "flight.bin"); }
#else
int main(void) { return run("flight.bin"); }
#endif
