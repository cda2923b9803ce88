/* Yardstick for `mecanum-jax bench`: RK4 of the paper's inertial equations (2.43)-(2.45)
 * with wheel friction, vectorised over variants the way a careful C programmer would:
 * variants in blocks laid out structure-of-arrays, the per-variant constants computed once,
 * the variant loop of each RK4 stage an `omp simd` loop (with -O3 -ffast-math the
 * compiler calls the vector sin, cos and tanh of glibc's libmvec), and the blocks shared
 * between the cores with OpenMP.  Not part of the library; the bench compiles it with the
 * system compiler when present.
 *
 * params: (n, 12) rows m0 m1 J0 J1 J2 l R rho1 rho2 b tau_c omega_s
 * torques: (T, 4) shared by all variants, held over each step of size h
 * state: (n, 10) in/out: x y psi xd yd psid phi1..4 (world velocities)
 */
#include <math.h>

#define BLOCK 256 /* variants per block: the block's RK4 arrays stay in L1/L2 */

typedef struct {
    double A[BLOCK], e[BLOCK], inv_jr[BLOCK], k4[BLOCK], m1d2[BLOCK], kd2[BLOCK];
    double inv_R[BLOCK], L1[BLOCK], L2[BLOCK], b[BLOCK], tau_c[BLOCK], inv_ws[BLOCK];
} Consts;

static void constants(const double *params, long nb, Consts *c) {
    for (long v = 0; v < nb; v++) {
        const double *p = params + 12 * v;
        const double m0 = p[0], m1 = p[1], J0 = p[2], J1 = p[3], J2 = p[4], l = p[5], R = p[6];
        const double rho1 = p[7], rho2 = p[8];
        const double m = m0 + 4 * m1, k = J1 / (R * R), d = rho1 - rho2;
        const double L1 = l + rho1, L2 = l + rho2;
        const double Jz = J0 + 4 * J2 + 2 * m1 * (rho1 * rho1 + rho2 * rho2 + 2 * l * l) + 2 * k * (L1 * L1 + L2 * L2);
        const double A = m + 4 * k, e = 2 * (m1 + k) * d;
        c->A[v] = A; c->e[v] = e; c->inv_jr[v] = 1.0 / (Jz - e * e / A);
        c->k4[v] = 4 * k; c->m1d2[v] = 2 * m1 * d; c->kd2[v] = 2 * k * d;
        c->inv_R[v] = 1.0 / R; c->L1[v] = L1; c->L2[v] = L2;
        c->b[v] = p[9]; c->tau_c[v] = p[10]; c->inv_ws[v] = 1.0 / p[11];
    }
}

/* dy = f(y + a * kin) for every variant of the block. */
static void stage(long nb, const Consts *restrict c, const double *restrict y, double a,
                  const double *restrict kin, const double *restrict M, double *restrict dy) {
    const double M1 = M[0], M2 = M[1], M3 = M[2], M4 = M[3];
#pragma omp simd
    for (long v = 0; v < nb; v++) {
        const double psi = y[2 * BLOCK + v] + a * kin[2 * BLOCK + v], xd = y[3 * BLOCK + v] + a * kin[3 * BLOCK + v];
        const double yd = y[4 * BLOCK + v] + a * kin[4 * BLOCK + v], pd = y[5 * BLOCK + v] + a * kin[5 * BLOCK + v];
        const double cs = cos(psi), sn = sin(psi), iR = c->inv_R[v], L1 = c->L1[v], L2 = c->L2[v];
        /* body velocities and wheel rates, (2.13)-(2.16) */
        const double u1 = cs * xd + sn * yd, u2 = -sn * xd + cs * yd;
        const double ph1 = (u1 - u2 - L2 * pd) * iR, ph2 = (u1 + u2 + L2 * pd) * iR;
        const double ph3 = (u1 + u2 - L1 * pd) * iR, ph4 = (u1 - u2 + L1 * pd) * iR;
        const double b = c->b[v], tc = c->tau_c[v], iw = c->inv_ws[v];
        const double Me1 = M1 - b * ph1 - tc * tanh(ph1 * iw), Me2 = M2 - b * ph2 - tc * tanh(ph2 * iw);
        const double Me3 = M3 - b * ph3 - tc * tanh(ph3 * iw), Me4 = M4 - b * ph4 - tc * tanh(ph4 * iw);
        const double A = c->A[v], e = c->e[v];
        const double r1 = -c->k4[v] * yd * pd - c->m1d2[v] * pd * pd * cs + ((cs + sn) * (Me1 + Me4) + (cs - sn) * (Me2 + Me3)) * iR;
        const double r2 = c->k4[v] * xd * pd - c->m1d2[v] * pd * pd * sn + (-(cs - sn) * (Me1 + Me4) + (cs + sn) * (Me2 + Me3)) * iR;
        const double r3 = -c->kd2[v] * pd * (xd * cs + yd * sn) + (L2 * (Me2 - Me1) + L1 * (Me4 - Me3)) * iR;
        const double pdd = (r3 - e * (sn * r1 - cs * r2) / A) * c->inv_jr[v];
        dy[0 * BLOCK + v] = xd; dy[1 * BLOCK + v] = yd; dy[2 * BLOCK + v] = pd;
        dy[3 * BLOCK + v] = (r1 - e * sn * pdd) / A;
        dy[4 * BLOCK + v] = (r2 + e * cs * pdd) / A;
        dy[5 * BLOCK + v] = pdd;
        dy[6 * BLOCK + v] = ph1; dy[7 * BLOCK + v] = ph2; dy[8 * BLOCK + v] = ph3; dy[9 * BLOCK + v] = ph4;
    }
}

void rollout(long n, long T, double h, const double *params, const double *torques, double *state) {
#pragma omp parallel for schedule(static)
    for (long v0 = 0; v0 < n; v0 += BLOCK) {
        const long nb = n - v0 < BLOCK ? n - v0 : BLOCK;
        Consts c;
        static const double zero[10][BLOCK]; /* k1 is f(y + 0 * zero) */
        double y[10][BLOCK], k1[10][BLOCK], k2[10][BLOCK], k3[10][BLOCK], k4[10][BLOCK];
        constants(params + 12 * v0, nb, &c);
        for (long v = 0; v < nb; v++)
            for (int j = 0; j < 10; j++) y[j][v] = state[10 * (v0 + v) + j];
        for (long i = 0; i < T; i++) {
            const double *M = torques + 4 * i;
            stage(nb, &c, &y[0][0], 0.0, &zero[0][0], M, &k1[0][0]);
            stage(nb, &c, &y[0][0], 0.5 * h, &k1[0][0], M, &k2[0][0]);
            stage(nb, &c, &y[0][0], 0.5 * h, &k2[0][0], M, &k3[0][0]);
            stage(nb, &c, &y[0][0], h, &k3[0][0], M, &k4[0][0]);
            for (int j = 0; j < 10; j++) {
#pragma omp simd
                for (long v = 0; v < nb; v++) y[j][v] += h / 6 * (k1[j][v] + 2 * k2[j][v] + 2 * k3[j][v] + k4[j][v]);
            }
        }
        for (long v = 0; v < nb; v++)
            for (int j = 0; j < 10; j++) state[10 * (v0 + v) + j] = y[j][v];
    }
}
