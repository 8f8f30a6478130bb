/* The CMG's RK4 step in C: CMGPlant._accel and CMGPlant.step (rigs/cmg/plant.py), expression
 * for expression, in the same order, so the state is the same to the last bit (IEEE double,
 * no contraction into fused multiply-adds, libm's sin, cos and tanh as Python's math module
 * calls them). Built and loaded by hil.plants.native; tests/test_native_kernels.py compares
 * the two step for step.
 *
 * x: the state [th1 th2 th3 th4 w1 w2 w3 w4] (rad, rad/s), updated in place.
 * k: the mass-matrix constants [a b kab kcid jbcd icd jd] (kg m^2), as CMGPlant computes them.
 * u: the torques [T1 T2 T3 T4] (N m), held over the step.
 * dt: the step (s); substeps: RK4 steps of dt / substeps.
 * brakes: bit 0, 1, 2 = gimbal 1, 2, 3 braked.
 * fr: friction [viscous x4 (N m s/rad), coulomb x4 (N m), coulomb velocity (rad/s)] or NULL.
 */
#include <math.h>
#include <stddef.h>

static void accel(const double *k, int brakes, const double *fr, double q2, double q3,
                  double w1, double w2, double w3, double w4, double t1, double t2,
                  double t3, double t4, double *out)
{
    double s2 = sin(q2), c2 = cos(q2), s3 = sin(q3), c3 = cos(q3);
    double a = k[0], b = k[1], kab = k[2], kcid = k[3], jbcd = k[4], icd = k[5], jd = k[6];
    double s3s3 = s3 * s3;
    double pp = kcid + a * s3s3;
    double m11 = kab + b * s2 * s2 + pp * c2 * c2;
    double m12 = a * c2 * c3 * s3;
    double m13 = -icd * s2;
    double m14 = jd * c2 * s3;
    double m22 = jbcd - a * s3s3;
    double m24 = jd * c3;
    double d11_2 = 2.0 * s2 * c2 * (b - pp);
    double d12_2 = -a * s2 * c3 * s3;
    double d13_2 = -icd * c2;
    double d14_2 = -jd * s2 * s3;
    double d11_3 = 2.0 * a * s3 * c3 * c2 * c2;
    double d12_3 = a * c2 * (c3 * c3 - s3s3);
    double d14_3 = jd * c2 * c3;
    double d22_3 = -2.0 * a * s3 * c3;
    double d24_3 = -jd * s3;
    double v21 = d11_2 * w1 + d12_2 * w2 + d13_2 * w3 + d14_2 * w4;
    double v22 = d12_2 * w1;
    double v23 = d13_2 * w1;
    double v24 = d14_2 * w1;
    double v31 = d11_3 * w1 + d12_3 * w2 + d14_3 * w4;
    double v32 = d12_3 * w1 + d22_3 * w2 + d24_3 * w4;
    double v34 = d14_3 * w1 + d24_3 * w2;
    double r1 = t1 - (v21 * w2 + v31 * w3);
    double r2 = t2 - (v22 * w2 + v32 * w3 - 0.5 * (w1 * v21 + w2 * v22 + w3 * v23 + w4 * v24));
    double r3 = t3 - (v23 * w2 - 0.5 * (w1 * v31 + w2 * v32 + w4 * v34));
    double r4 = t4 - (v24 * w2 + v34 * w3);
    double inv44, s11, s12, s22, g1, g2, a1, a2, a3, a4;
    if (fr != NULL) {
        double vs = fr[8];
        r1 -= fr[0] * w1 + fr[4] * tanh(w1 / vs);
        r2 -= fr[1] * w2 + fr[5] * tanh(w2 / vs);
        r3 -= fr[2] * w3 + fr[6] * tanh(w3 / vs);
        r4 -= fr[3] * w4 + fr[7] * tanh(w4 / vs);
    }
    inv44 = 1.0 / jd;
    s11 = m11 - m14 * m14 * inv44;
    s12 = m12 - m14 * m24 * inv44;
    s22 = m22 - m24 * m24 * inv44;
    g1 = r1 - m14 * r4 * inv44;
    g2 = r2 - m24 * r4 * inv44;
    if (!(brakes & 4)) {
        double inv33 = 1.0 / icd;
        s11 -= m13 * m13 * inv33;
        g1 -= m13 * r3 * inv33;
    }
    if ((brakes & 1) && (brakes & 2)) {
        a1 = a2 = 0.0;
    } else if (brakes & 1) {
        a1 = 0.0;
        a2 = g2 / s22;
    } else if (brakes & 2) {
        a2 = 0.0;
        a1 = g1 / s11;
    } else {
        double det = s11 * s22 - s12 * s12;
        a1 = (s22 * g1 - s12 * g2) / det;
        a2 = (s11 * g2 - s12 * g1) / det;
    }
    a3 = (brakes & 4) ? 0.0 : (r3 - m13 * a1) / icd;
    a4 = (r4 - m14 * a1 - m24 * a2) * inv44;
    out[0] = a1;
    out[1] = a2;
    out[2] = a3;
    out[3] = a4;
}

void cmg_rk4(double *x, const double *k, const double *u, double dt, int substeps,
             int brakes, const double *fr)
{
    double t1 = u[0], t2 = u[1], t3 = u[2], t4 = u[3];
    double h = dt / (double)substeps;
    double q1 = x[0], q2 = x[1], q3 = x[2], q4 = x[3];
    double w1 = x[4], w2 = x[5], w3 = x[6], w4 = x[7];
    double hh = 0.5 * h, h6 = h / 6.0;
    double a1[4], a2[4], a3[4], a4[4];
    int i;
    for (i = 0; i < substeps; i++) {
        double w1b, w2b, w3b, w4b, w1c, w2c, w3c, w4c, w1d, w2d, w3d, w4d;
        accel(k, brakes, fr, q2, q3, w1, w2, w3, w4, t1, t2, t3, t4, a1);
        w1b = w1 + hh * a1[0]; w2b = w2 + hh * a1[1]; w3b = w3 + hh * a1[2];
        w4b = w4 + hh * a1[3];
        accel(k, brakes, fr, q2 + hh * w2, q3 + hh * w3, w1b, w2b, w3b, w4b, t1, t2, t3, t4,
              a2);
        w1c = w1 + hh * a2[0]; w2c = w2 + hh * a2[1]; w3c = w3 + hh * a2[2];
        w4c = w4 + hh * a2[3];
        accel(k, brakes, fr, q2 + hh * w2b, q3 + hh * w3b, w1c, w2c, w3c, w4c, t1, t2, t3, t4,
              a3);
        w1d = w1 + h * a3[0]; w2d = w2 + h * a3[1]; w3d = w3 + h * a3[2];
        w4d = w4 + h * a3[3];
        accel(k, brakes, fr, q2 + h * w2c, q3 + h * w3c, w1d, w2d, w3d, w4d, t1, t2, t3, t4,
              a4);
        q1 += h6 * (w1 + 2.0 * (w1b + w1c) + w1d);
        q2 += h6 * (w2 + 2.0 * (w2b + w2c) + w2d);
        q3 += h6 * (w3 + 2.0 * (w3b + w3c) + w3d);
        q4 += h6 * (w4 + 2.0 * (w4b + w4c) + w4d);
        w1 += h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0]);
        w2 += h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1]);
        w3 += h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2]);
        w4 += h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3]);
    }
    x[0] = q1; x[1] = q2; x[2] = q3; x[3] = q4;
    x[4] = w1; x[5] = w2; x[6] = w3; x[7] = w4;
}
