/*
 * fdf_estimator.c -- the fault-degree estimator after isolation (runtime/estimator.py,
 * the seed's section 4 corrected).
 *
 * The isolated filter's residual is r_k = C G^(k-k_df) T_i a + Z C e_ref,k with the
 * reference system e_ref,k+1 = G e_ref,k - gamma_i u_i,k: linear in (a, Z), solved by
 * whitened least squares over the growing window since the isolation.  The state holds
 * the regressors Q = G^k T_i and e_ref and the normal equations H theta = g with the
 * residual energy rr; the seed's eq. 20 ||r - r_df|| / ||C e_ref|| is reported beside.
 *
 * Numerical approach where it differs from the kernel's: the kernel solves the small
 * system H X = [g, e_last] and takes det(H) with LAPACK (LU with partial pivoting);
 * here the same LU with partial pivoting is written out for the (v+1) x (v+1) system,
 * so the two agree to round-off of that factorisation.
 */

#include <math.h>
#include <string.h>

#include "fdf_filter.h"

/* LU with partial pivoting of the n x n matrix A (in place); det and the solution of
 * A X = B for the two right-hand sides in B (n x 2, row-major, overwritten). */
static double lu_solve(double *A, double *B, int n)
{
    double det = 1.0;
    int k, i, j;
    for (k = 0; k < n; k++) {
        int piv = k;
        for (i = k + 1; i < n; i++)
            if (fabs(A[i * n + k]) > fabs(A[piv * n + k]))
                piv = i;
        if (piv != k) {
            for (j = 0; j < n; j++) {
                double t = A[k * n + j]; A[k * n + j] = A[piv * n + j]; A[piv * n + j] = t;
            }
            for (j = 0; j < 2; j++) {
                double t = B[k * 2 + j]; B[k * 2 + j] = B[piv * 2 + j]; B[piv * 2 + j] = t;
            }
            det = -det;
        }
        det *= A[k * n + k];
        if (A[k * n + k] == 0.0)
            return 0.0;
        for (i = k + 1; i < n; i++) {
            double l = A[i * n + k] / A[k * n + k];
            A[i * n + k] = l;
            for (j = k + 1; j < n; j++)
                A[i * n + j] -= l * A[k * n + j];
            for (j = 0; j < 2; j++)
                B[i * 2 + j] -= l * B[k * 2 + j];
        }
    }
    for (k = n - 1; k >= 0; k--)
        for (j = 0; j < 2; j++) {
            double acc = B[k * 2 + j];
            for (i = k + 1; i < n; i++)
                acc -= A[k * n + i] * B[i * 2 + j];
            B[k * 2 + j] = acc / A[k * n + k];
        }
    return det;
}

/* Start at the isolation: Q = the detection space, e_ref = 0, r_df = own residual now,
 * empty normal equations. */
static void start(FdfState *next, const FdfStep *step, int surf)
{
    const double *r_own = step->prod + FDF_NZ + fdf_surface_filter[surf] * FDF_MY;
    memcpy(next->Q, fdf_T[step->design][surf], sizeof next->Q);
    memset(next->e_ref, 0, sizeof next->e_ref);
    memcpy(next->r_df, r_own, sizeof next->r_df);
    memset(next->H, 0, sizeof next->H);
    memset(next->g, 0, sizeof next->g);
    next->rr = next->count = next->est_time = 0.0;
}

/* The normal equations grown by this step's whitened regressors [w C Q, w C e_ref] and
 * residual w r_own; the two unwhitened norms of eq. 20. */
static void accumulate(FdfState *next, const FdfStep *step, int surf, double *ref_norm,
                       double *diff_norm)
{
    const double *r_own = step->prod + FDF_NZ + fdf_surface_filter[surf] * FDF_MY;
    double ref2 = 0.0, diff2 = 0.0, gram[FDF_NTH + 1][FDF_NTH + 1];
    int k, l, a, b;
    /* the Gram sum first, then added to the normal equations, as the kernel does */
    memset(gram, 0, sizeof gram);
    for (k = 0; k < FDF_MY; k++) {
        double w = fdf_whiten[k], phi[FDF_NTH + 1], cref = 0.0, cw = 0.0;
        for (a = 0; a < FDF_V; a++) {
            double acc = 0.0;
            for (l = 0; l < FDF_N; l++)
                acc += (w * fdf_C[k * FDF_N + l]) * next->Q[l * FDF_V + a];
            phi[a] = acc;
        }
        for (l = 0; l < FDF_N; l++) {
            cw += (w * fdf_C[k * FDF_N + l]) * next->e_ref[l];
            cref += fdf_C[k * FDF_N + l] * next->e_ref[l];
        }
        phi[FDF_V] = cw;
        phi[FDF_V + 1] = w * r_own[k];
        for (a = 0; a <= FDF_NTH; a++)
            for (b = 0; b <= FDF_NTH; b++)
                gram[a][b] += phi[a] * phi[b];
        ref2 += cref * cref;
        diff2 += (r_own[k] - next->r_df[k]) * (r_own[k] - next->r_df[k]);
    }
    for (a = 0; a < FDF_NTH; a++) {
        for (b = 0; b < FDF_NTH; b++)
            next->H[a * FDF_NTH + b] += gram[a][b];
        next->g[a] += gram[a][FDF_NTH];
    }
    next->rr += gram[FDF_NTH][FDF_NTH];
    next->count += FDF_MY;
    next->est_time += step->h;
    *ref_norm = sqrt(ref2);
    *diff_norm = sqrt(diff2);
}

/* Q' = G Q, e_ref' = G e_ref - gamma_i u_i. */
static void propagate(FdfState *next, const FdfStep *step, int surf, const double *u)
{
    const double *G = fdf_G[step->design][surf], *gam = fdf_gamma[step->design][surf];
    double Q[FDF_N * FDF_V], e[FDF_N];
    int i, j, c;
    for (i = 0; i < FDF_N; i++) {
        double acc = 0.0;
        for (c = 0; c < FDF_V; c++) {
            double q = 0.0;
            for (j = 0; j < FDF_N; j++)
                q += G[i * FDF_N + j] * next->Q[j * FDF_V + c];
            Q[i * FDF_V + c] = q;
        }
        for (j = 0; j < FDF_N; j++)
            acc += G[i * FDF_N + j] * next->e_ref[j];
        e[i] = acc + (-gam[i]) * u[fdf_input_index[surf]];
    }
    memcpy(next->Q, Q, sizeof Q);
    memcpy(next->e_ref, e, sizeof e);
}

/* Z and its standard error from the normal equations (NAN where not yet well posed:
 * collinear regressors, or no degree of freedom). */
static void solve(const FdfState *next, int surf, double *zhat, double *zstd)
{
    const double *s = next->settings;
    double Hs[FDF_NTH * FDF_NTH], X[FDF_NTH * 2], det, diag = 1.0, dof, sigma2, f, W00 = 0.0;
    int i, mixed = 0, p_eff = fdf_orders[surf] + 1;
    memcpy(Hs, next->H, sizeof Hs);
    for (i = 0; i < FDF_Q; i++)
        mixed |= fdf_orders[i] != FDF_V;
    if (mixed)  /* padded columns of Q (lower detection orders) get a unit diagonal */
        for (i = fdf_orders[surf]; i < FDF_V; i++)
            Hs[i * FDF_NTH + i] += 1.0;
    dof = next->count - (mixed ? p_eff : FDF_NTH);
    for (i = 0; i < FDF_NTH; i++) {
        diag *= Hs[i * FDF_NTH + i];
        X[i * 2] = next->g[i];
        X[i * 2 + 1] = i == FDF_V ? 1.0 : 0.0;
    }
    *zhat = *zstd = NAN;
    {
        double A[FDF_NTH * FDF_NTH];
        memcpy(A, Hs, sizeof A);
        det = lu_solve(A, X, FDF_NTH);
    }
    /* well posed when the regressors are not collinear: det(H) / prod diag(H); the
     * estimator's dof is positive from its first sample on when m_y > p */
    if (!(det / diag > 1e-10) || (!FDF_DOF_POSITIVE && !(dof > 0)))
        return;
    for (i = 0; i < FDF_NTH; i++)
        W00 += next->g[i] * X[i * 2];
    sigma2 = fmax(next->rr - W00, 0.0) / dof;
    f = s[FDF_P_DEGREE_STD_INFLATION];  /* the filter colours the noise: calibrated */
    *zhat = X[FDF_V * 2];
    *zstd = sqrt(sigma2 * X[FDF_V * 2 + 1] * (f * f));
}

void fdf_estimator(const FdfState *prev, FdfState *next, FdfStep *step, const double *u)
{
    const double *s = prev->settings;
    double ref_norm, diff_norm, zhat, zstd;
    int surf, i, valid;
    for (i = 0; i < FDF_Q; i++) {
        step->degree[i] = step->degree_std[i] = step->degree_paper[i] = NAN;
        step->status[i] = FDF_DEGREE_NONE;
    }
    if (next->isolated == 0)  /* the estimator's state (a copy of prev) holds */
        return;
    surf = next->isolated - 1;
    if (step->isolated_now)
        start(next, step, surf);
    accumulate(next, step, surf, &ref_norm, &diff_norm);
    solve(next, surf, &zhat, &zstd);
    propagate(next, step, surf, u);
    valid = zstd <= s[FDF_P_DEGREE_STD_GATE] &&
            next->est_time >= s[FDF_P_DEGREE_MIN_TIME] - 1e-9 * step->h;
    step->degree[surf] = zhat;
    step->degree_std[surf] = zstd;
    step->degree_paper[surf] = ref_norm > 0 ? diff_norm / ref_norm : NAN;
    step->status[surf] = !valid ? FDF_DEGREE_ESTIMATING
                       : (zhat >= 0 && zhat <= 1) ? FDF_DEGREE_VALID : FDF_DEGREE_OUT_OF_RANGE;
    for (i = 0; i < FDF_N * FDF_V; i++)
        step->finite &= isfinite(next->Q[i]) != 0;
    for (i = 0; i < FDF_N; i++)
        step->finite &= isfinite(next->e_ref[i]) != 0;
    for (i = 0; i < FDF_NTH * FDF_NTH; i++)
        step->finite &= isfinite(next->H[i]) != 0;
    for (i = 0; i < FDF_NTH; i++)
        step->finite &= isfinite(next->g[i]) != 0;
    step->finite &= isfinite(next->rr) != 0;
}
