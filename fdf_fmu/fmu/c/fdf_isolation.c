/*
 * fdf_isolation.c -- the isolation search (runtime/evaluation.py isolate).
 *
 * Once a fault is detected, the candidate is the surface whose direction best explains
 * its filter's residual among all surfaces above their noise floor; a tie at purity 1
 * goes to the strongest evidence (1e-9 times the measure over its noise floor, at most
 * 1e3).  With several filters, another filter's best surface explaining its residual
 * nearly as well (within purity_margin) makes the residual ambiguous: wait.  The same
 * candidate for isolation_confirm_time latches the isolation.
 */

#include <math.h>

#include "fdf_filter.h"

void fdf_isolation(const FdfState *prev, FdfState *next, FdfStep *step)
{
    const double *s = prev->settings;
    double h = step->h, score[FDF_Q], best_purity;
    int i, best = 0, pos;
    step->isolated_now = 0;
    next->isolated = prev->isolated;
    next->isolation_time = prev->isolation_time;
    if (!step->searching) {  /* nothing detected yet, or already isolated: no search */
        next->cand = 0;
        next->cand_time = 0.0;
        return;
    }
    for (i = 0; i < FDF_Q; i++) {
        double strength = step->measure[i] / (s[FDF_P_THRESHOLD_SCALE] * fdf_T0[i]);
        score[i] = strength > 1.0 ? step->purity[i] + 1e-9 * fmin(strength, 1e3) : -1.0;
        if (score[i] > score[best])
            best = i;  /* the first of equal maxima, as numpy's argmax */
    }
    best_purity = step->purity[best];
    pos = best_purity >= s[FDF_P_MIN_PURITY] && score[best] >= 0.0;
    if (FDF_NF > 1) {
        double rival = -1.0;
        for (i = 0; i < FDF_Q; i++)
            if (fdf_surface_filter[i] != fdf_surface_filter[best] && score[i] > rival)
                rival = score[i];
        pos = pos && best_purity - rival >= s[FDF_P_PURITY_MARGIN];
    }
    next->cand = pos ? best + 1 : 0;
    next->cand_time = pos ? (next->cand == prev->cand ? prev->cand_time + h : h) : 0.0;
    /* a positive candidate has cand_time >= h: max(., h/2) also says cand > 0 */
    if (next->cand_time >= fmax(s[FDF_P_ISOLATION_CONFIRM_TIME] - 1e-9 * h, 0.5 * h)) {
        step->isolated_now = 1;
        next->isolated = next->cand;
        next->isolation_time = step->time;
    }
}
