/* float32 policy: the runtime of flight_server.control.policy, in single precision. */
#include <math.h>

#include "policy.h"
#include "policy_data.h"

/* r1_mpc at t by linear interpolation and the expert quaternion nearest to t */
static void ref_axis(float t, float r[3], const float **q_ref) {
    float s = t / PD_DT;
    int i = (int)s;
    if (i >= PD_T - 1) {
        r[0] = pd_r1[PD_T - 1][0];
        r[1] = pd_r1[PD_T - 1][1];
        r[2] = pd_r1[PD_T - 1][2];
        *q_ref = pd_qref[PD_T - 1];
        return;
    }
    float a = s - (float)i;
    for (int k = 0; k < 3; k++)
        r[k] = pd_r1[i][k] + a * (pd_r1[i + 1][k] - pd_r1[i][k]);
    *q_ref = pd_qref[a >= 0.5f ? i + 1 : i];
}

void policy_f32(const float x[14], float u[3], float omega_nn[3]) {
    float in[14], h1[PD_N], h2[PD_N];
    float t = x[13];
    t = t < 0.0f ? 0.0f : (t > PD_DURATION ? PD_DURATION : t);
    for (int k = 0; k < 6; k++)
        in[k] = x[k];
    float w = x[6], qx = x[7], qy = x[8], qz = x[9];
    float r[3];
    const float *qr;
    ref_axis(t, r, &qr);
    /* b = R^T r1, first two components: r1 in body coordinates */
    float bx = (1.0f - 2.0f * (qy * qy + qz * qz)) * r[0] + 2.0f * (qx * qy + w * qz) * r[1]
               + 2.0f * (qx * qz - w * qy) * r[2];
    float by = 2.0f * (qx * qy - w * qz) * r[0] + (1.0f - 2.0f * (qx * qx + qz * qz)) * r[1]
               + 2.0f * (qy * qz + w * qx) * r[2];
    float n = sqrtf(bx * bx + by * by);
    float c = 1.0f, s = 0.0f;
    if (n > 1e-6f) {
        c = bx / n;
        s = by / n;
    }
    omega_nn[0] = c * x[10] + s * x[11];
    omega_nn[1] = -s * x[10] + c * x[11];
    omega_nn[2] = x[12];
#if PD_ALIGNED
    float hw = 1.0f + c, hz = s;
    float hn = sqrtf(hw * hw + hz * hz);
    if (hn < 1e-12f) {
        hw = 0.0f;
        hz = 1.0f;
    } else {
        hw /= hn;
        hz /= hn;
    }
    float q4[4] = {w * hw - qz * hz, qx * hw + qy * hz, qy * hw - qx * hz, qz * hw + w * hz};
#else
    float q4[4] = {w, qx, qy, qz};
#endif
    float sign = q4[0] * qr[0] + q4[1] * qr[1] + q4[2] * qr[2] + q4[3] * qr[3] < 0.0f ? -1.0f
                                                                                    : 1.0f;
    for (int k = 0; k < 4; k++)
        in[6 + k] = sign * q4[k];
#if PD_ALIGNED
    for (int k = 0; k < 3; k++)
        in[10 + k] = omega_nn[k];
#else
    for (int k = 0; k < 3; k++)
        in[10 + k] = x[10 + k];
#endif
#if PD_PHASE
    if (t >= PD_PHASE_START + PD_PHASE_PERIOD) {
        int m = (int)((t - PD_PHASE_START) / PD_PHASE_PERIOD);
        if (m > PD_PHASE_REPEATS - 1)
            m = PD_PHASE_REPEATS - 1;
        t = t - (float)m * PD_PHASE_PERIOD;
    }
#endif
    in[13] = t;
    for (int k = 0; k < 14; k++)
        in[k] = (in[k] - pd_in_mean[k]) * pd_in_inv_std[k];
    for (int j = 0; j < PD_N; j++) {
        float z = pd_b1[j];
        for (int k = 0; k < 14; k++)
            z += pd_w1[j][k] * in[k];
        h1[j] = tanhf(z);
    }
    for (int j = 0; j < PD_N; j++) {
        float z = pd_b2[j];
        for (int k = 0; k < PD_N; k++)
            z += pd_w2[j][k] * h1[k];
        h2[j] = tanhf(z);
    }
    float y[3];
    for (int j = 0; j < 3; j++) {
        float z = pd_b3[j];
        for (int k = 0; k < PD_N; k++)
            z += pd_w3[j][k] * h2[k];
        y[j] = pd_out_mean[j] + pd_out_std[j] * z;
    }
    u[0] = y[0];
#if PD_ALIGNED
    u[1] = c * y[1] - s * y[2];
    u[2] = s * y[1] + c * y[2];
#else
    u[1] = y[1];
    u[2] = y[2];
#endif
}
