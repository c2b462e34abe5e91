/*
 * fdf_bank.c -- the filter bank and the residual evaluation (runtime/kernel.py _advance,
 * runtime/evaluation.py measures and detect), the clock, the skipped step and the
 * checks of parameters and restored states.
 *
 * The linear part of a step is the kernel's product [z', r, a, p] = M [z, u, y] with
 * the kernel's own matrix M for the shipped step size; the moving mean squares, the
 * threshold, the alarms and the purity follow the kernel expression by expression, so
 * that the two agree to round-off (the summation order of a dot product is the only
 * difference).
 */

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fdf_filter.h"

void fdf_reset(FdfState *st)
{
    int p, w, i;
    memset(st, 0, sizeof *st);
    st->detection_time = NAN;
    st->isolation_time = NAN;
    for (p = 0; p < FDF_NPARAM; p++)
        st->settings[p] = fdf_parameters[p].start;
    /* the diagnosis (runtime/diagnosis.py DiagnosisState.zeros): window w starts after
     * the delay line's fill and w spacings; no decision yet */
    st->dg_decided_time = st->dg_pend_time = st->dg_detection_time = NAN;
    for (w = 0; w < FDF_NW; w++) {
        st->dg_age[w] = -w * FDF_DG_SPACING_STEPS - FDF_DG_START_STEPS;
        for (i = 0; i < FDF_NA; i++)
            st->dg_psi[w][i * FDF_NA + i] = 1.0;
    }
    for (i = 0; i < FDF_NA; i++)
        st->dg_est_psi[i * FDF_NA + i] = st->dg_blk_pi[i * FDF_NA + i] = 1.0;
    for (i = 0; i < FDF_Q; i++)
        st->dg_degree[i] = st->dg_std[i] = st->dg_detectable[i] = NAN;
}

/* The moving mean squares S' = beta S + (1 - beta) (squared tail), as the kernel's
 * S_prev * beta + sq @ A (A holds the factors 1 - beta, and (1 - beta) w for y). */
static void mean_squares(const FdfState *prev, FdfState *next, const FdfStep *step,
                         const double *u, const double *y)
{
    const double *s = prev->settings, *r = step->prod + FDF_NZ;
    const double *a = r + FDF_R, *pp = a + FDF_Q;
    double bw = exp(-step->h / s[FDF_P_WINDOW_TIME]);
    double bu = exp(-step->h / s[FDF_P_INPUT_TIME_CONSTANT]);
    double cw = 1 - bw, cu = 1 - bu, cy = (1 - bu) * s[FDF_P_STATE_WEIGHT], acc = 0.0;
    int i, j;
    for (i = 0; i < FDF_Q; i++) {
        next->S[i] = prev->S[i] * bw + a[i] * a[i] * cw;
        next->S[FDF_Q + 1 + i] = prev->S[FDF_Q + 1 + i] * bw + pp[i] * pp[i] * cw;
    }
    for (j = 0; j < FDF_MU; j++)
        acc += u[j] * u[j] * cu;
    for (j = 0; j < FDF_MY; j++)
        acc += y[j] * y[j] * cy;
    next->S[FDF_Q] = prev->S[FDF_Q] * bu + acc;
    for (j = 0; j < FDF_NF; j++) {
        double e = 0.0;
        for (i = 0; i < FDF_MY; i++)
            e += r[j * FDF_MY + i] * r[j * FDF_MY + i] * cw;
        next->S[2 * FDF_Q + 1 + j] = prev->S[2 * FDF_Q + 1 + j] * bw + e;
    }
}

/* Measures, threshold, alarms and purity from the new mean squares. */
static void evaluate(const FdfState *prev, FdfState *next, FdfStep *step)
{
    const double *s = prev->settings, *S = next->S;
    double h = step->h, scale = s[FDF_P_THRESHOLD_SCALE];
    double alarm_after = s[FDF_P_PERSISTENCE_TIME] - 1e-9 * h;
    int i;
    step->input_measure = sqrt(S[FDF_Q]);
    for (i = 0; i < FDF_Q; i++) {
        double thr, along, rest;
        int above;
        step->measure[i] = sqrt(S[i]);
        if (s[FDF_P_THRESHOLD_MODE] == 0.0) {  /* adaptive: s (T0 + k u_bar) */
            thr = step->input_measure * fdf_k[i];
            thr += fdf_T0[i];
            if (scale != 1.0)
                thr *= scale;
        } else {
            thr = scale * fdf_fixed[i];
        }
        step->threshold[i] = thr;
        above = step->measure[i] > thr;
        next->alarm_time[i] = above ? prev->alarm_time[i] + h : 0.0;
        step->alarm[i] = above && next->alarm_time[i] >= alarm_after;
        /* the sensor-noise share of each energy removed (runtime/evaluation.py) */
        along = fmax(S[FDF_Q + 1 + i] - fdf_noise_p[i], 0.0);
        rest = fmax(S[2 * FDF_Q + 1 + fdf_surface_filter[i]] - fdf_noise_r[i], 1e-300);
        step->purity[i] = along / fmax(rest, along);
    }
}

void fdf_stacked_product(const double *M, int rows, const double *s, int ns,
                         const double *u, const double *y, double *out)
{
    const int cols = ns + FDF_MU + FDF_MY;
    int i, j;
    for (i = 0; i < rows; i++) {
        const double *row = M + (size_t)i * cols;
        double acc = 0.0;
        for (j = 0; j < ns; j++)
            acc += row[j] * s[j];
        for (j = 0; j < FDF_MU; j++)
            acc += row[ns + j] * u[j];
        for (j = 0; j < FDF_MY; j++)
            acc += row[ns + FDF_MU + j] * y[j];
        out[i] = acc;
    }
}

void fdf_bank(const FdfState *prev, FdfState *next, FdfStep *step, const double *u,
              const double *y, const double *corr)
{
    int i, f, any = 0;
    fdf_stacked_product(fdf_M[step->design], FDF_NROW, prev->z, FDF_NZ, u, y, step->prod);
    memcpy(next->z, step->prod, sizeof next->z);
    for (f = 0; f < FDF_NF; f++)
        for (i = 0; i < FDF_N; i++)
            next->z[f * FDF_N + i] += corr[i];
    mean_squares(prev, next, step, u, y);
    evaluate(prev, next, step);
    step->time = prev->t;
    step->finite = 1;
    for (i = 0; i < FDF_NROW; i++)
        step->finite &= isfinite(step->prod[i]) != 0;
    for (i = 0; i < FDF_NS; i++)
        step->finite &= isfinite(next->S[i]) != 0;
    for (i = 0; i < FDF_Q; i++)
        any |= step->alarm[i];
    next->detected = prev->detected || any;
    next->detection_time = next->detected && !prev->detected ? prev->t : prev->detection_time;
    step->searching = next->detected && prev->isolated == 0;
}

/* The clock is a compensated (Kahan) sum of the steps, as in the kernel: t_k = k h to
 * round-off instead of drifting by an ulp per step. */
void fdf_advance_clock(const FdfState *prev, FdfState *next, double h)
{
    volatile double dt = h - prev->t_comp, t_next = prev->t + dt;
    next->t = t_next;
    next->t_comp = (t_next - prev->t) - dt;
}

/* A step whose sample is not used (runtime/kernel.py skip): the filters predict over it
 * open loop, the estimator's regressors take the same step, the measures, timers and
 * decisions hold. */
int fdf_skip(const FdfState *prev, FdfState *next, const double *command, double h,
             int design)
{
    const double *Phi = fdf_Phi[design], *Gam = fdf_Gam[design];
    double u[FDF_MU], corr[FDF_N];  /* the bank's inputs: the surface positions */
    int f, i, j, c, finite = 1;
    *next = *prev;
    fdf_actuator_positions(prev, next, command, design, u, corr);
    for (f = 0; f < FDF_NF; f++)
        for (i = 0; i < FDF_N; i++) {
            double acc = 0.0, bu = 0.0;
            for (j = 0; j < FDF_N; j++)
                acc += prev->z[f * FDF_N + j] * Phi[i * FDF_N + j];
            for (j = 0; j < FDF_MU; j++)
                bu += u[j] * Gam[i * FDF_MU + j];
            next->z[f * FDF_N + i] = FDF_ACTUATED ? (acc + bu) + corr[i] : acc + bu;
            finite &= isfinite(next->z[f * FDF_N + i]) != 0;
        }
    if (prev->isolated) {
        int surf = prev->isolated - 1;
        for (i = 0; i < FDF_N; i++) {
            for (c = 0; c < FDF_V; c++) {
                double acc = 0.0;
                for (j = 0; j < FDF_N; j++)
                    acc += Phi[i * FDF_N + j] * prev->Q[j * FDF_V + c];
                next->Q[i * FDF_V + c] = acc;
                finite &= isfinite(acc) != 0;
            }
            {
                double acc = 0.0;
                for (j = 0; j < FDF_N; j++)
                    acc += Phi[i * FDF_N + j] * prev->e_ref[j];
                next->e_ref[i] = acc - fdf_gamma[design][surf][i] * u[fdf_input_index[surf]];
                finite &= isfinite(next->e_ref[i]) != 0;
            }
        }
        next->est_time = prev->est_time + h;
    }
    fdf_diagnosis_predict(prev, next, command, design);
    fdf_advance_clock(prev, next, h);
    return finite ? 0 : 1;
}

int fdf_parameter_problem(int p, double value, char *why, size_t size)
{
    const FdfParameter *q = &fdf_parameters[p];
    why[0] = '\0';
    if (!isfinite(value))
        snprintf(why, size, "%s must be a finite number, got %.17g", q->name, value);
    else if (q->integer && value != floor(value))
        snprintf(why, size, "%s must be an integer, got %.17g", q->name, value);
    else if (value < q->min || (q->min_exclusive && value == q->min))
        snprintf(why, size, "%s must be %s %.17g, got %.17g", q->name,
                 q->min_exclusive ? ">" : ">=", q->min, value);
    else if (value > q->max)
        snprintf(why, size, "%s must be <= %.17g, got %.17g", q->name, q->max, value);
    else if (q->built && value != q->start)
        /* they size the diagnosis windows and blocks, give the observer's Riccati
         * solution or the lags' prior: the generated tables hold them */
        snprintf(why, size, "%s = %.17g: the native FMU was generated for %.17g (it fixes "
                 "the diagnosis windows and observer at build); rebuild with the new value",
                 q->name, value, q->start);
    else if (p == FDF_P_DIAGNOSIS_MIN_WINDOW
             && value > fdf_parameters[FDF_P_DIAGNOSIS_WINDOW].start)
        /* runtime/settings.py validate: the window is built, so its start is its value */
        snprintf(why, size, "diagnosis_min_window = %.17g s is longer than diagnosis_window "
                 "= %.17g s: no window would ever be evaluated (every flight would stay "
                 "nominal)", value, fdf_parameters[FDF_P_DIAGNOSIS_WINDOW].start);
    return why[0] != '\0';
}

static int bad_field(char *why, size_t size, const char *name, double value, const char *what)
{
    snprintf(why, size, "kernel state field '%s' holds %.17g: %s", name, value, what);
    return 1;
}

#define FINITE(name, a, n) do { int k_; for (k_ = 0; k_ < (n); k_++) if (!isfinite((a)[k_])) \
    return bad_field(why, size, name, (a)[k_], "must be finite"); } while (0)
#define NONNEGATIVE(name, a, n) do { int k_; for (k_ = 0; k_ < (n); k_++) \
    if (!(isfinite((a)[k_]) && (a)[k_] >= 0)) \
    return bad_field(why, size, name, (a)[k_], "must be finite and >= 0"); } while (0)

/* The kernel's _check_fields: a state no step could have produced is refused. */
int fdf_state_problem(const FdfState *st, char *why, size_t size)
{
    int p;
    FINITE("t_comp", &st->t_comp, 1);
    FINITE("z", st->z, FDF_NZ);
    FINITE("e_ref", st->e_ref, FDF_N);
    FINITE("Q", st->Q, FDF_N * FDF_V);
    FINITE("H", st->H, FDF_NTH * FDF_NTH);
    FINITE("g", st->g, FDF_NTH);
    FINITE("r_df", st->r_df, FDF_MY);
    NONNEGATIVE("t", &st->t, 1);
    NONNEGATIVE("S", st->S, FDF_NS);
    NONNEGATIVE("alarm_time", st->alarm_time, FDF_Q);
    NONNEGATIVE("cand_time", &st->cand_time, 1);
    NONNEGATIVE("rr", &st->rr, 1);
    NONNEGATIVE("N", &st->count, 1);
    NONNEGATIVE("est_time", &st->est_time, 1);
    if (st->cand < 0 || st->cand > FDF_Q)
        return bad_field(why, size, "cand", st->cand, "must be a surface number in 0..q");
    if (st->isolated < 0 || st->isolated > FDF_Q)
        return bad_field(why, size, "isolated", st->isolated, "must be a surface number in 0..q");
    if (st->detected != 0 && st->detected != 1)
        return bad_field(why, size, "detected", st->detected, "must be 0 or 1");
    if (st->detected ? !(isfinite(st->detection_time) && st->detection_time >= 0)
                     : !isnan(st->detection_time))
        return bad_field(why, size, "detection_time", st->detection_time,
                         "must be finite and >= 0 once latched, nan before");
    if (st->isolated ? !(isfinite(st->isolation_time) && st->isolation_time >= 0)
                     : !isnan(st->isolation_time))
        return bad_field(why, size, "isolation_time", st->isolation_time,
                         "must be finite and >= 0 once latched, nan before");
    if (st->isolated && !st->detected)
        return bad_field(why, size, "isolated", st->isolated,
                         "a surface can only be isolated after detection");
    for (p = 0; p < FDF_NPARAM; p++)
        if (fdf_parameter_problem(p, st->settings[p], why, size))
            return 1;
    return fdf_diagnosis_problem(st, why, size);
}
