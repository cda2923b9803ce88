/* Yardstick for `mecanum-jax bench`: RK4 of the paper's inertial equations (2.43)-(2.45)
 * with wheel friction, vectorised over variants (OpenMP over variants where available).
 * Not part of the library; the bench compiles it with the system compiler when present.
 *
 * params: (n, 12) rows m0 m1 J0 J1 J2 l R rho1 rho2 b tau_c omega_s
 * torques: (T, 4) shared by all variants, held over each step of size h
 * state: (n, 10) in/out: x y psi xd yd psid phi1..4 (world velocities)
 */
#include <math.h>

static void rhs(const double *p, const double *y, const double *M, double *dy) {
    const double m0 = p[0], m1 = p[1], J0 = p[2], J1 = p[3], J2 = p[4], l = p[5], R = p[6];
    const double rho1 = p[7], rho2 = p[8], b = p[9], tau_c = p[10], omega_s = p[11];
    const double m = m0 + 4 * m1, k = J1 / (R * R), d = rho1 - rho2;
    const double L1 = l + rho1, L2 = l + rho2;
    const double Jz = J0 + 4 * J2 + 2 * m1 * (rho1 * rho1 + rho2 * rho2 + 2 * l * l) + 2 * k * (L1 * L1 + L2 * L2);
    const double psi = y[2], xd = y[3], yd = y[4], pd = y[5];
    const double c = cos(psi), s = sin(psi);
    /* body velocities and wheel rates, (2.13)-(2.16) */
    const double u1 = c * xd + s * yd, u2 = -s * xd + c * yd;
    double ph[4] = {(u1 - u2 - L2 * pd) / R, (u1 + u2 + L2 * pd) / R, (u1 + u2 - L1 * pd) / R, (u1 - u2 + L1 * pd) / R};
    double Me[4];
    for (int i = 0; i < 4; i++) Me[i] = M[i] - b * ph[i] - tau_c * tanh(ph[i] / omega_s);
    const double A = m + 4 * k, e = 2 * (m1 + k) * d;
    const double r1 = -4 * k * yd * pd - 2 * m1 * pd * pd * c * d + ((c + s) * (Me[0] + Me[3]) + (c - s) * (Me[1] + Me[2])) / R;
    const double r2 = 4 * k * xd * pd - 2 * m1 * pd * pd * s * d + (-(c - s) * (Me[0] + Me[3]) + (c + s) * (Me[1] + Me[2])) / R;
    const double r3 = -2 * k * d * pd * (xd * c + yd * s) + (L2 * (Me[1] - Me[0]) + L1 * (Me[3] - Me[2])) / R;
    const double pdd = (r3 - e * (s * r1 - c * r2) / A) / (Jz - e * e / A);
    dy[0] = xd; dy[1] = yd; dy[2] = pd;
    dy[3] = (r1 - e * s * pdd) / A;
    dy[4] = (r2 + e * c * pdd) / A;
    dy[5] = pdd;
    for (int i = 0; i < 4; i++) dy[6 + i] = ph[i];
}

void rollout(long n, long T, double h, const double *params, const double *torques, double *state) {
#pragma omp parallel for schedule(static)
    for (long v = 0; v < n; v++) {
        const double *p = params + 12 * v;
        double *y = state + 10 * v;
        double k1[10], k2[10], k3[10], k4[10], t[10];
        for (long i = 0; i < T; i++) {
            const double *M = torques + 4 * i;
            rhs(p, y, M, k1);
            for (int j = 0; j < 10; j++) t[j] = y[j] + 0.5 * h * k1[j];
            rhs(p, t, M, k2);
            for (int j = 0; j < 10; j++) t[j] = y[j] + 0.5 * h * k2[j];
            rhs(p, t, M, k3);
            for (int j = 0; j < 10; j++) t[j] = y[j] + h * k3[j];
            rhs(p, t, M, k4);
            for (int j = 0; j < 10; j++) y[j] += h / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]);
        }
    }
}
