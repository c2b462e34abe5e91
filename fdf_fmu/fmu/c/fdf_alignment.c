/*
 * fdf_alignment.c -- is y one step off u?  The u/y pairing check (runtime/alignment.py).
 *
 * Three observers of the sampled plant run on the pairings (u_k, y_k), (u_k, y_k-1) and
 * (u_k-1, y_k); one product [s'; r] = K [s; u; y] steps them (K generated from the
 * kernel's monitor for every shipped step).  When the aligned pairing's whitened mean
 * square is well above the noise and a shifted one explains the data RATIO times better
 * for HOLD seconds, the skew is reported (+1 early, -1 late): model mismatch, not damage.
 */

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fdf_filter.h"

int fdf_alignment(FdfAlignment *al, const double *u, const double *y, const double *corr,
                  int design, double h)
{
    const double beta = fdf_align_beta[design];
    double v[FDF_AROWS];
    int i, j, cand = 0;
    memcpy(al->s + FDF_AS - FDF_N, corr, FDF_N * sizeof *corr);  /* this step's correction */
    fdf_stacked_product(fdf_align_K[design], FDF_AROWS, al->s, FDF_AS, u, y, v);
    memcpy(al->s, v, sizeof al->s);
    for (i = 0; i < 3; i++) {
        double r2 = 0.0;
        for (j = 0; j < FDF_MY; j++) {
            double r = v[FDF_AS + i * FDF_MY + j];
            r2 += r * r * (fdf_align_whiten[j] * fdf_align_whiten[j]);
        }
        al->E[i] = beta * al->E[i] + (1.0 - beta) * r2;
    }
    if (al->E[0] > FDF_ALIGN_FLOOR * FDF_MY) {
        if (al->E[1] * FDF_ALIGN_RATIO < al->E[0])
            cand = 1;
        else if (al->E[2] * FDF_ALIGN_RATIO < al->E[0])
            cand = -1;
    }
    al->held = cand && cand == al->candidate ? al->held + h : (cand ? h : 0.0);
    al->candidate = cand;
    al->skew = al->held >= FDF_ALIGN_HOLD - 1e-9 * h ? cand : 0;
    return al->skew;
}

int fdf_alignment_problem(const FdfAlignment *al, char *why, size_t size)
{
    int i;
    for (i = 0; i < FDF_AS; i++)
        if (!isfinite(al->s[i]))
            return snprintf(why, size, "alignment state 's' must be finite"), 1;
    for (i = 0; i < 3; i++)
        if (!(isfinite(al->E[i]) && al->E[i] >= 0))
            return snprintf(why, size, "alignment state 'E' must be finite and >= 0"), 1;
    if (!(isfinite(al->held) && al->held >= 0) || al->candidate < -1 || al->candidate > 1 ||
        al->skew < -1 || al->skew > 1)
        return snprintf(why, size, "alignment state out of range"), 1;
    return 0;
}
