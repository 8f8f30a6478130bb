/* The OS4 bench's RK4 step in C: OS4BenchPlant.advance (rigs/os4/plant.py), expression for
 * expression, in the same order, so the state is the same to the last bit (IEEE double, no
 * contraction into fused multiply-adds). Built and loaded by hil.plants.native;
 * tests/test_native_kernels.py compares the two step for step.
 *
 * x: [phi theta psi (rad), their rates (rad/s), omega_m1..4 (rad/s), theta_m1..4 (rad)],
 *    updated in place.
 * c: [r b d tau load_coeff Ix Iy Iz Iy-Iz Iz-Ix Ix-Iy J_r/Ix J_r/Iy l/Ix l/Iy], the constants
 *    advance hoists (SI units).
 * v: the four motor drives u / (k_m tau) (rad/s^2), held over the step.
 * dt: the step (s); substeps: RK4 steps of dt / substeps; held: the frame is held (the
 *    attitude does not move, the motors do).
 */
#include <math.h>

static void f(const double *c, int held, const double *v, double dphi, double dth,
              double dpsi, double w1, double w2, double w3, double w4, double *o)
{
    double r = c[0], b = c[1], dd = c[2], tau = c[3], lc = c[4];
    double ix = c[5], iy = c[6], iz = c[7], cx = c[8], cy = c[9], cz = c[10];
    double gx = c[11], gy = c[12], lx = c[13], ly = c[14];
    if (held) {
        o[0] = o[1] = o[2] = 0.0;
    } else {
        double p1 = w1 / r, p2 = w2 / r, p3 = w3 / r, p4 = w4 / r;
        double s1 = p1 * p1, s2 = p2 * p2, s3 = p3 * p3, s4 = p4 * p4;
        double om_r = p2 + p4 - p1 - p3;
        o[0] = dth * dpsi * cx / ix - gx * dth * om_r + lx * (b * (s4 - s2));
        o[1] = dphi * dpsi * cy / iy + gy * dphi * om_r + ly * (b * (s3 - s1));
        o[2] = dphi * dth * cz / iz + dd * (s1 + s3 - s2 - s4) / iz;
    }
    o[3] = -w1 / tau - lc * w1 * fabs(w1) + v[0];
    o[4] = -w2 / tau - lc * w2 * fabs(w2) + v[1];
    o[5] = -w3 / tau - lc * w3 * fabs(w3) + v[2];
    o[6] = -w4 / tau - lc * w4 * fabs(w4) + v[3];
}

void os4_rk4(double *x, const double *c, const double *v, double dt, int substeps, int held)
{
    double h = dt / (double)substeps;
    double e0 = x[0], e1 = x[1], e2 = x[2], r0 = x[3], r1 = x[4], r2 = x[5];
    double w1 = x[6], w2 = x[7], w3 = x[8], w4 = x[9];
    double t1 = x[10], t2 = x[11], t3 = x[12], t4 = x[13];
    double hh = 0.5 * h, h6 = h / 6.0;
    double k1[7], k2[7], k3[7], k4[7];
    int i;
    for (i = 0; i < substeps; i++) {
        double d0, d1, d2, g0, g1, g2, j0, j1, j2, l0, l1, l2, q0, q1, q2;
        double u1, u2, u3, u4, y1, y2, y3, y4, z1, z2, z3, z4;
        f(c, held, v, r0, r1, r2, w1, w2, w3, w4, k1);
        if (held) { d0 = d1 = d2 = 0.0; } else { d0 = r0; d1 = r1; d2 = r2; }
        q0 = r0 + hh * k1[0]; q1 = r1 + hh * k1[1]; q2 = r2 + hh * k1[2];
        u1 = w1 + hh * k1[3]; u2 = w2 + hh * k1[4]; u3 = w3 + hh * k1[5]; u4 = w4 + hh * k1[6];
        f(c, held, v, q0, q1, q2, u1, u2, u3, u4, k2);
        if (held) { g0 = g1 = g2 = 0.0; } else { g0 = q0; g1 = q1; g2 = q2; }
        q0 = r0 + hh * k2[0]; q1 = r1 + hh * k2[1]; q2 = r2 + hh * k2[2];
        y1 = w1 + hh * k2[3]; y2 = w2 + hh * k2[4]; y3 = w3 + hh * k2[5]; y4 = w4 + hh * k2[6];
        f(c, held, v, q0, q1, q2, y1, y2, y3, y4, k3);
        if (held) { j0 = j1 = j2 = 0.0; } else { j0 = q0; j1 = q1; j2 = q2; }
        q0 = r0 + h * k3[0]; q1 = r1 + h * k3[1]; q2 = r2 + h * k3[2];
        z1 = w1 + h * k3[3]; z2 = w2 + h * k3[4]; z3 = w3 + h * k3[5]; z4 = w4 + h * k3[6];
        f(c, held, v, q0, q1, q2, z1, z2, z3, z4, k4);
        if (held) { l0 = l1 = l2 = 0.0; } else { l0 = q0; l1 = q1; l2 = q2; }
        e0 = e0 + h6 * (d0 + 2 * g0 + 2 * j0 + l0);
        e1 = e1 + h6 * (d1 + 2 * g1 + 2 * j1 + l1);
        e2 = e2 + h6 * (d2 + 2 * g2 + 2 * j2 + l2);
        r0 = r0 + h6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]);
        r1 = r1 + h6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]);
        r2 = r2 + h6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2]);
        t1 = t1 + h6 * (w1 + 2 * u1 + 2 * y1 + z1);
        t2 = t2 + h6 * (w2 + 2 * u2 + 2 * y2 + z2);
        t3 = t3 + h6 * (w3 + 2 * u3 + 2 * y3 + z3);
        t4 = t4 + h6 * (w4 + 2 * u4 + 2 * y4 + z4);
        w1 = w1 + h6 * (k1[3] + 2 * k2[3] + 2 * k3[3] + k4[3]);
        w2 = w2 + h6 * (k1[4] + 2 * k2[4] + 2 * k3[4] + k4[4]);
        w3 = w3 + h6 * (k1[5] + 2 * k2[5] + 2 * k3[5] + k4[5]);
        w4 = w4 + h6 * (k1[6] + 2 * k2[6] + 2 * k3[6] + k4[6]);
    }
    x[0] = e0; x[1] = e1; x[2] = e2; x[3] = r0; x[4] = r1; x[5] = r2;
    x[6] = w1; x[7] = w2; x[8] = w3; x[9] = w4;
    x[10] = t1; x[11] = t2; x[12] = t3; x[13] = t4;
}
