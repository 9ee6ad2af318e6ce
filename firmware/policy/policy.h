/* The exported MLP policy: the state as the flight server's runtime takes it, in, and the
 * wrench [F, tau_x, tau_y] in the body frame, out (flight_server.control.policy).
 *
 * x = [p (3) m, v (3) m/s, q (4) [w, x, y, z] body to world, omega (3) rad/s body, t (s)]:
 * the runtime clamps t to [0, duration], maps it through the phase map when the policy has
 * one, aligns q and omega onto the expert's body x-axis (frame alignment), normalises the 14
 * inputs, runs two tanh hidden layers and the linear output layer, scales the
 * output to SI and turns the torques back into the body frame.
 *
 * policy_f32: everything in float32.
 * policy_q15: integers only, for cores without an FPU (Cortex-M0): weights and hidden
 * activations q15 (int16) with a power-of-two scale per neuron, the normalised inputs Q20
 * and the first layer's weights 24-bit (int32), 64-bit accumulators, tanh by a 513-entry
 * table, the alignment in Q30. Inputs and outputs are int32 in the formats below.
 * Both write omega_nn (the aligned body rates the tube monitor checks).
 */
#ifndef POLICY_H
#define POLICY_H

#include <stdint.h>

/* fixed-point input formats: value = integer * 2^-Q (the time is an integer of microseconds) */
#define POLICY_Q_P 24     /* p (m) and v (m/s): +-128, resolution 6e-8 */
#define POLICY_Q_QUAT 30  /* quaternion components */
#define POLICY_Q_OMEGA 20 /* omega and omega_nn (rad/s): +-2048 rad/s, resolution 1e-6 */
#define POLICY_Q_XN 20    /* normalised network inputs (int32): +-2048 standard deviations */

void policy_f32(const float x[14], float u[3], float omega_nn[3]);

/* x: p, v in Q24, q in Q30, omega in Q20, t in microseconds; u[k] = integer * 2^-policy_q_u[k]
 * (N, N m); omega_nn in Q20 */
void policy_q15(const int32_t x[14], int32_t u[3], int32_t omega_nn[3]);
extern const int8_t policy_q_u[3];

#endif
