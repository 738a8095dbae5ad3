/* The paper's per-pattern / per-step gradient descent (experiment=paper), written out in C.
 *
 * The same rules as the TorchScript functions _sgd_epoch (mobile_nn/models/elman.py) and
 * _online_epoch_sgd (mobile_nn/control.py), for the networks they are written for
 * (bipolar activations, pose features, increment target, body-frame error inputs): one
 * update after every pattern or control step on 3-11-element vectors, where a torch op
 * costs microseconds of dispatch and these loops cost nanoseconds. Weights are updated in
 * place. Compiled at first use by mobile_nn/ckernels.py; plain C99 and libm, IEEE
 * arithmetic (no -ffast-math).
 */
#include <math.h>
#include <stdlib.h>

static double wrap(double a) { return atan2(sin(a), cos(a)); }
static double bip(double x) { return tanh(0.5 * x); }

static int all_finite(const double *a, long n) {
    for (long i = 0; i < n; i++)
        if (!isfinite(a[i])) return 0;
    return 1;
}

/* One epoch of the predictor's per-pattern rule over S sequences of T patterns.
 * u (S, T, 2), q (S, T+1, 3); VH (H, 5), VC (H, H), Vb (H), W (3, H), Wb (3).
 * Returns 1 if the weights stayed finite; *sq_out = summed pose squared error. */
int elman_sgd_epoch(int S, int T, int H, const double *u, const double *q, double *VH, double *VC,
                    double *Vb, double *W, double *Wb, const double *alpha, const double *beta,
                    double u_c, double u_s, const double *q_c, const double *q_s, const double *d_scale,
                    double lr, int parallel, double *sq_out) {
    double *hco = calloc(H, sizeof(double)), *h = calloc(H, sizeof(double));
    double *dnet = calloc(H, sizeof(double));
    double sq = 0.0;
    int finite = 1;
    for (int s = 0; s < S; s++) {
        for (int j = 0; j < H; j++) hco[j] = h[j] = 0.0;
        double q_in[3];
        for (int i = 0; i < 3; i++) q_in[i] = q[(long)s * (T + 1) * 3 + i];
        for (int k = 0; k < T; k++) {
            const double *qk = q + ((long)s * (T + 1) + k) * 3;
            if (!parallel)
                for (int i = 0; i < 3; i++) q_in[i] = qk[i];
            for (int j = 0; j < H; j++) hco[j] = alpha[j] * hco[j] + beta[j] * h[j];
            double G[5];
            const double *uk = u + ((long)s * T + k) * 2;
            G[0] = (uk[0] - u_c) / u_s;
            G[1] = (uk[1] - u_c) / u_s;
            for (int i = 0; i < 3; i++) G[2 + i] = (q_in[i] - q_c[i]) / q_s[i];
            for (int j = 0; j < H; j++) {
                double a = 0.0, b = 0.0;
                for (int i = 0; i < 5; i++) a += VH[j * 5 + i] * G[i];
                for (int i = 0; i < H; i++) b += VC[j * H + i] * hco[i];
                h[j] = bip(a + b - Vb[j]);
            }
            double dq[3], gO[3];
            for (int i = 0; i < 3; i++) {
                double o = 0.0;
                for (int j = 0; j < H; j++) o += W[i * H + j] * h[j];
                double q_hat = q_in[i] + d_scale[i] * (o - Wb[i]);
                dq[i] = qk[3 + i] - q_hat;
                q_in[i] = q_hat;
            }
            dq[2] = wrap(dq[2]);
            for (int i = 0; i < 3; i++) gO[i] = -dq[i] / d_scale[i];
            for (int j = 0; j < H; j++) {
                double a = 0.0;
                for (int i = 0; i < 3; i++) a += W[i * H + j] * gO[i];
                dnet[j] = a * (0.5 * (1.0 - h[j] * h[j]));
            }
            for (int i = 0; i < 3; i++) {
                for (int j = 0; j < H; j++) W[i * H + j] -= lr * (gO[i] * h[j]);
                Wb[i] += lr * gO[i];
            }
            for (int j = 0; j < H; j++) {
                for (int i = 0; i < 5; i++) VH[j * 5 + i] -= lr * (dnet[j] * G[i]);
                for (int i = 0; i < H; i++) VC[j * H + i] -= lr * (dnet[j] * hco[i]);
                Vb[j] += lr * dnet[j];
            }
            sq += dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2];
        }
        finite = finite && all_finite(VH, (long)H * 5) && all_finite(W, (long)3 * H);
    }
    free(hco); free(h); free(dnet);
    *sq_out = sq;
    return finite;
}

/* One epoch of the controller's per-step rule for B robots through the frozen predictor.
 * q0 (B, 3), qr1 (n, 3) = q_r(k+1), dr (n, 3) = q_r(k+2) - q_r(k+1);
 * controller V (Hc, 8), Vb (Hc), W (2, Hc), Wb (2), d_scale2 (6);
 * predictor VH (Hp, 5), VC (Hp, Hp), PVb (Hp), PW (3, Hp), PWb (3).
 * The loss is the mean over robots of eq. 32; sums of robot 0's squared errors go to
 * *sq_out (tracking) and *msq_out (model). Returns 1 if weights and errors stayed finite. */
int mlp_online_epoch(int B, int n, int Hc, int Hp, const double *q0, const double *qr1, const double *dr,
                     double *V, double *Vb, double *W, double *Wb, double u_c, double u_s,
                     const double *d_scale2, const double *VH, const double *VC, const double *PVb,
                     const double *PW, const double *PWb, const double *alpha, const double *beta,
                     const double *q_c, const double *q_s, const double *d_scale, double lr, int literal,
                     double Ts, double L, double *sq_out, double *msq_out) {
    double *q = malloc(sizeof(double) * B * 3), *u_prev = calloc(B * 2, sizeof(double));
    double *hco = calloc((long)B * Hp, sizeof(double)), *h = calloc((long)B * Hp, sizeof(double));
    double *z = malloc(sizeof(double) * B * 8), *hc = malloc(sizeof(double) * B * Hc);
    double *u = malloc(sizeof(double) * B * 2);
    double *gW = malloc(sizeof(double) * 2 * Hc), *gWb = malloc(sizeof(double) * 2);
    double *gV = malloc(sizeof(double) * Hc * 8), *gVb = malloc(sizeof(double) * Hc);
    double *dnet = malloc(sizeof(double) * Hp), *dnet_c = malloc(sizeof(double) * Hc);
    for (int i = 0; i < B * 3; i++) q[i] = q0[i];
    double sq = 0.0, msq = 0.0, inv_B = 1.0 / B;
    for (int k = 0; k < n; k++) {
        const double *r1 = qr1 + (long)k * 3, *rk = dr + (long)k * 3;
        for (int i = 0; i < 2 * Hc; i++) gW[i] = 0.0;
        for (int i = 0; i < Hc * 8; i++) gV[i] = 0.0;
        for (int i = 0; i < Hc; i++) gVb[i] = 0.0;
        gWb[0] = gWb[1] = 0.0;
        for (int b = 0; b < B; b++) {
            double *qb = q + b * 3, *zb = z + b * 8, *hcb = hc + (long)b * Hc, *ub = u + b * 2;
            double *hcob = hco + (long)b * Hp, *hb = h + (long)b * Hp;
            /* controller: body-frame error to q_r(k+1), body-frame reference increment, u(k-1) */
            double c = cos(qb[2]), s = sin(qb[2]);
            double x0 = r1[0] - qb[0], y0 = r1[1] - qb[1], t0 = wrap(r1[2] - qb[2]);
            double e[6] = {c * x0 + s * y0, c * y0 - s * x0, t0, c * rk[0] + s * rk[1], c * rk[1] - s * rk[0], rk[2]};
            for (int i = 0; i < 6; i++) zb[i] = e[i] / d_scale2[i];
            zb[6] = (u_prev[b * 2] - u_c) / u_s;
            zb[7] = (u_prev[b * 2 + 1] - u_c) / u_s;
            for (int j = 0; j < Hc; j++) {
                double a = 0.0;
                for (int i = 0; i < 8; i++) a += V[j * 8 + i] * zb[i];
                hcb[j] = bip(a - Vb[j]);
            }
            for (int i = 0; i < 2; i++) {
                double a = 0.0;
                for (int j = 0; j < Hc; j++) a += W[i * Hc + j] * hcb[j];
                ub[i] = u_c + u_s * (a - Wb[i]);
            }
            /* predictor step from the measured pose */
            double G[5] = {(ub[0] - u_c) / u_s, (ub[1] - u_c) / u_s, (qb[0] - q_c[0]) / q_s[0],
                           (qb[1] - q_c[1]) / q_s[1], (qb[2] - q_c[2]) / q_s[2]};
            for (int j = 0; j < Hp; j++) hcob[j] = hcob[j] * alpha[j] + hb[j] * beta[j];
            for (int j = 0; j < Hp; j++) {
                double a = 0.0, bb = 0.0;
                for (int i = 0; i < 5; i++) a += VH[j * 5 + i] * G[i];
                for (int i = 0; i < Hp; i++) bb += VC[j * Hp + i] * hcob[i];
                hb[j] = bip(a + bb - PVb[j]);
            }
            double q_m[3];
            for (int i = 0; i < 3; i++) {
                double a = 0.0;
                for (int j = 0; j < Hp; j++) a += PW[i * Hp + j] * hb[j];
                q_m[i] = qb[i] + d_scale[i] * (a - PWb[i]);
            }
            double dx = r1[0] - q_m[0], dy = r1[1] - q_m[1], dth = wrap(r1[2] - q_m[2]);
            double g_qm[3];
            if (literal) {
                double cm = cos(q_m[2]), sm = sin(q_m[2]);
                g_qm[0] = -(cm * dx + sm * dy) * inv_B;
                g_qm[1] = -(-sm * dx + cm * dy) * inv_B;
            } else {
                g_qm[0] = -dx * inv_B;
                g_qm[1] = -dy * inv_B;
            }
            g_qm[2] = -dth * inv_B;
            /* back through the frozen predictor to u, then through the controller */
            for (int j = 0; j < Hp; j++) {
                double a = 0.0;
                for (int i = 0; i < 3; i++) a += g_qm[i] * d_scale[i] * PW[i * Hp + j];
                dnet[j] = a * (0.5 * (1.0 - hb[j] * hb[j]));
            }
            double g_uff[2];
            for (int i = 0; i < 2; i++) {
                double a = 0.0;
                for (int j = 0; j < Hp; j++) a += dnet[j] * VH[j * 5 + i];
                g_uff[i] = (a / u_s) * u_s;
            }
            for (int j = 0; j < Hc; j++) {
                double a = g_uff[0] * W[j] + g_uff[1] * W[Hc + j];
                dnet_c[j] = a * (0.5 * (1.0 - hcb[j] * hcb[j]));
            }
            for (int i = 0; i < 2; i++) {
                for (int j = 0; j < Hc; j++) gW[i * Hc + j] += g_uff[i] * hcb[j];
                gWb[i] += g_uff[i];
            }
            for (int j = 0; j < Hc; j++) {
                for (int i = 0; i < 8; i++) gV[j * 8 + i] += dnet_c[j] * zb[i];
                gVb[j] += dnet_c[j];
            }
            if (b == 0) msq += dx * dx + dy * dy + dth * dth;
        }
        for (int i = 0; i < 2; i++) {
            for (int j = 0; j < Hc; j++) W[i * Hc + j] -= lr * gW[i * Hc + j];
            Wb[i] += lr * gWb[i];
        }
        for (int j = 0; j < Hc; j++) {
            for (int i = 0; i < 8; i++) V[j * 8 + i] -= lr * gV[j * 8 + i];
            Vb[j] += lr * gVb[j];
        }
        /* the plant moves with the applied control */
        for (int b = 0; b < B; b++) {
            double *qb = q + b * 3, *ub = u + b * 2;
            double v = (ub[0] + ub[1]) / 2.0, w = (ub[0] - ub[1]) / L, th0 = qb[2];
            qb[0] += Ts * (v * cos(th0));
            qb[1] += Ts * (v * sin(th0));
            qb[2] += Ts * w;
            u_prev[b * 2] = ub[0];
            u_prev[b * 2 + 1] = ub[1];
        }
        double ex = r1[0] - q[0], ey = r1[1] - q[1], et = wrap(r1[2] - q[2]);
        sq += ex * ex + ey * ey + et * et;
    }
    int finite = all_finite(V, (long)Hc * 8) && all_finite(W, (long)2 * Hc) && isfinite(sq);
    *sq_out = sq;
    *msq_out = msq;
    free(q); free(u_prev); free(hco); free(h); free(z); free(hc); free(u); free(gW); free(gWb);
    free(gV); free(gVb); free(dnet); free(dnet_c);
    return finite;
}
