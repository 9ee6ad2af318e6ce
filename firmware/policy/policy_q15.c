/* Fixed-point policy (integers only): q15 weights and activations, 64-bit accumulators,
 * the frame alignment in Q30. See policy.h for the formats. */
#include "policy.h"
#include "policy_data.h"

#define ONE30 ((int32_t)1 << 30)

/* round(a * 2^-s) of a 64-bit value, s >= 1 */
static int64_t rshift(int64_t a, int s) { return (a + ((int64_t)1 << (s - 1))) >> s; }

/* Q30 product */
static int32_t m30(int32_t a, int32_t b) { return (int32_t)rshift((int64_t)a * b, 30); }

/* sum += a * b for int16 a, b into a 64-bit sum. On a Cortex-M0 (ARMv6-M: eight low
 * registers, no 64-bit accumulate) the exact sum is kept as two 32-bit sums of each
 * product's upper (signed) and lower 16 bits, which cannot overflow below 32768 terms and
 * stay in registers; elsewhere a 64-bit multiply-accumulate. */
#if defined(__ARM_ARCH_6M__)
#define DOT_BEGIN int32_t dot_hi = 0, dot_lo = 0
#define DOT_ADD(a, b)                                                                       \
    do {                                                                                    \
        int32_t prod_ = (int32_t)(a) * (b);                                                 \
        dot_hi += prod_ >> 16;                                                              \
        dot_lo += prod_ & 0xFFFF;                                                           \
    } while (0)
#define DOT_SUM ((int64_t)dot_hi * 65536 + dot_lo)
#else
#define DOT_BEGIN int64_t dot_acc = 0
#define DOT_ADD(a, b) (dot_acc += (int32_t)(a) * (b))
#define DOT_SUM dot_acc
#endif

/* floor(sqrt(v)) */
static uint32_t isqrt64(uint64_t v) {
    uint64_t r = 0, bit = (uint64_t)1 << 62;
    while (bit > v)
        bit >>= 2;
    while (bit) {
        if (v >= r + bit) {
            v -= r + bit;
            r = (r >> 1) + bit;
        } else {
            r >>= 1;
        }
        bit >>= 2;
    }
    return (uint32_t)r;
}

static int32_t sat32(int64_t v) {
    return (int32_t)(v > INT32_MAX ? INT32_MAX : (v < INT32_MIN ? INT32_MIN : v));
}

/* tanh of a pre-activation z (Q16) in q15: the table (step 1/64) with linear
 * interpolation, saturating at |z| = 8 */
static int16_t tanh_q15(int64_t z) {
    int neg = z < 0;
    uint64_t a = (uint64_t)(neg ? -z : z);
    int32_t y;
    if (a >= ((uint64_t)512 << 10)) {
        y = pq_tanh[512];
    } else {
        uint32_t i = (uint32_t)(a >> 10), f = (uint32_t)(a & 1023u);
        int32_t t0 = pq_tanh[i], t1 = pq_tanh[i + 1];
        y = t0 + (((t1 - t0) * (int32_t)f + 512) >> 10);
    }
    return (int16_t)(neg ? -y : y);
}

/* the first layer: out[j] = tanh(b[j] + sum_k w[j][k] in[k]) with 32-bit inputs and
 * weights (Q24 significands: the network is most sensitive to these) */
static void layer_in(const int32_t *in, int16_t *out) {
    for (int j = 0; j < PD_N; j++) {
        const int32_t *row = pq_w1[j];
        int64_t acc = pq_b1[j];
        for (int k = 0; k < 14; k++)
            acc += (int64_t)row[k] * in[k];
        out[j] = tanh_q15(rshift(acc, pq_s1[j]));
    }
}

/* a hidden layer: out[j] = tanh(b[j] + sum_k w[j][k] in[k]), the sum shifted to Q16 */
static void layer(int n_out, int n_in, const int16_t *w, const int32_t *b, const uint8_t *sh,
                  const int16_t *in, int16_t *out) {
    for (int j = 0; j < n_out; j++) {
        const int16_t *row = w + j * n_in;
        DOT_BEGIN;
        for (int k = 0; k < n_in; k++)
            DOT_ADD(row[k], in[k]);
        out[j] = tanh_q15(rshift(DOT_SUM + b[j], sh[j]));
    }
}

void policy_q15(const int32_t x[14], int32_t u[3], int32_t omega_nn[3]) {
    int32_t raw[14];
    int32_t xn[14];
    int16_t h1[PD_N], h2[PD_N];
    int32_t t = x[13];
    t = t < 0 ? 0 : (t > PD_DURATION_US ? PD_DURATION_US : t);
    for (int k = 0; k < 6; k++)
        raw[k] = x[k];
    int64_t w = x[6], qx = x[7], qy = x[8], qz = x[9];
    /* r1_mpc at t (linear interpolation) and the nearest expert quaternion */
    int32_t r[3];
    const int16_t *qr;
    int32_t i = t / PD_DT_US;
    if (i >= PD_T - 1) {
        r[0] = pq_r1[PD_T - 1][0];
        r[1] = pq_r1[PD_T - 1][1];
        r[2] = pq_r1[PD_T - 1][2];
        qr = pq_qref[PD_T - 1];
    } else {
        int32_t a = (t - i * PD_DT_US) * PD_DT_RECIP_Q30; /* Q30 */
        for (int k = 0; k < 3; k++)
            r[k] = pq_r1[i][k]
                   + (int32_t)rshift((int64_t)a * ((int64_t)pq_r1[i + 1][k] - pq_r1[i][k]), 30);
        qr = pq_qref[a >= ONE30 / 2 ? i + 1 : i];
    }
    /* b = R^T r1, first two components (Q60 sums, then Q30) */
    const int64_t one60 = (int64_t)1 << 60;
    int64_t r00 = rshift(one60 - 2 * (qy * qy + qz * qz), 30);
    int64_t r10 = rshift(2 * (qx * qy + w * qz), 30);
    int64_t r20 = rshift(2 * (qx * qz - w * qy), 30);
    int64_t r01 = rshift(2 * (qx * qy - w * qz), 30);
    int64_t r11 = rshift(one60 - 2 * (qx * qx + qz * qz), 30);
    int64_t r21 = rshift(2 * (qy * qz + w * qx), 30);
    int32_t bx = (int32_t)rshift(r00 * r[0] + r10 * r[1] + r20 * r[2], 30);
    int32_t by = (int32_t)rshift(r01 * r[0] + r11 * r[1] + r21 * r[2], 30);
    int64_t n2 = (int64_t)bx * bx + (int64_t)by * by; /* Q60 */
    int32_t c = ONE30, s = 0;
    if (n2 > PQ_DEGENERATE_N2) {
        int64_t n = isqrt64((uint64_t)n2);
        c = (int32_t)((((int64_t)bx << 30) + (bx < 0 ? -n / 2 : n / 2)) / n);
        s = (int32_t)((((int64_t)by << 30) + (by < 0 ? -n / 2 : n / 2)) / n);
    }
    omega_nn[0] = m30(c, x[10]) + m30(s, x[11]);
    omega_nn[1] = m30(c, x[11]) - m30(s, x[10]);
    omega_nn[2] = x[12];
#if PD_ALIGNED
    /* quat(Rz(delta)) = [sqrt((1 + c) / 2), 0, 0, sign(s) sqrt((1 - c) / 2)] */
    int64_t hw = isqrt64((uint64_t)(((int64_t)ONE30 + c) >> 1) << 30);
    int64_t hz = isqrt64((uint64_t)(((int64_t)ONE30 - c) >> 1) << 30);
    if (s < 0)
        hz = -hz;
    int32_t q4[4] = {(int32_t)rshift(w * hw - qz * hz, 30), (int32_t)rshift(qx * hw + qy * hz, 30),
                     (int32_t)rshift(qy * hw - qx * hz, 30), (int32_t)rshift(qz * hw + w * hz, 30)};
#else
    int32_t q4[4] = {(int32_t)w, (int32_t)qx, (int32_t)qy, (int32_t)qz};
#endif
    int64_t dot = (int64_t)q4[0] * qr[0] + (int64_t)q4[1] * qr[1] + (int64_t)q4[2] * qr[2]
                  + (int64_t)q4[3] * qr[3];
    for (int k = 0; k < 4; k++)
        raw[6 + k] = dot < 0 ? -q4[k] : q4[k];
    for (int k = 0; k < 3; k++)
        raw[10 + k] = PD_ALIGNED ? omega_nn[k] : x[10 + k];
#if PD_PHASE
    if (t >= PD_PHASE_START_US + PD_PHASE_PERIOD_US) {
        int32_t m = (t - PD_PHASE_START_US) / PD_PHASE_PERIOD_US;
        if (m > PD_PHASE_REPEATS - 1)
            m = PD_PHASE_REPEATS - 1;
        t -= m * PD_PHASE_PERIOD_US;
    }
#endif
    raw[13] = t;
    /* (x - mean) / std in Q20: (raw - mean) * mul * 2^-shift */
    for (int k = 0; k < 14; k++)
        xn[k] = sat32(rshift(((int64_t)raw[k] - pq_in_mean[k]) * pq_in_mul[k], pq_in_shift[k]));
    layer_in(xn, h1);
    layer(PD_N, PD_N, &pq_w2[0][0], pq_b2, pq_s2, h1, h2);
    int32_t y[3];
    for (int j = 0; j < 3; j++) {
        DOT_BEGIN;
        for (int k = 0; k < PD_N; k++)
            DOT_ADD(pq_w3[j][k], h2[k]);
        y[j] = (int32_t)rshift(DOT_SUM + pq_b3[j], pq_s3[j]);
    }
    u[0] = y[0];
#if PD_ALIGNED
    u[1] = (int32_t)rshift((int64_t)c * y[1] - (int64_t)s * y[2], 30);
    u[2] = (int32_t)rshift((int64_t)s * y[1] + (int64_t)c * y[2], 30);
#else
    u[1] = y[1];
    u[2] = y[2];
#endif
}
