/* One OS4 propulsion group's RK4 step in C: OS4MotorPlant.advance (rigs/os4/motor.py),
 * expression for expression, in the same order, so the state is the same to the last bit
 * (IEEE double, no contraction into fused multiply-adds; built and loaded by hil.native).
 * tests/test_native_kernels.py compares the two step for step.
 *
 * x: [omega_m (rad/s), theta_m (rad), drive u / (k_m tau) (rad/s^2), dt (s)]; the first two
 *    are updated in place.
 * c: [tau (s), load_coeff (1/rad)] of MotorParams.
 * substeps: RK4 steps of dt / substeps.
 */
#include <math.h>

void motor_rk4(double *x, const double *c, int substeps)
{
    double w = x[0], th = x[1], drive = x[2], dt = x[3];
    double tau = c[0], lc = c[1];
    double h = dt / (double)substeps;
    double hh = 0.5 * h, h6 = h / 6.0;
    for (int i = 0; i < substeps; i++) {
        double k1 = -w / tau - lc * w * fabs(w) + drive;
        double y = w + hh * k1;
        double k2 = -y / tau - lc * y * fabs(y) + drive;
        y = w + hh * k2;
        double k3 = -y / tau - lc * y * fabs(y) + drive;
        y = w + h * k3;
        double k4 = -y / tau - lc * y * fabs(y) + drive;
        th += h * (w + h6 * (k1 + k2 + k3));
        w += h6 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    }
    x[0] = w;
    x[1] = th;
}
