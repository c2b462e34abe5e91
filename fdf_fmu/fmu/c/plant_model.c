/*
 * plant_model.c -- the linear plant with control-surface damage as the model part of
 * the generic FMI 2.0 glue (fmi2_glue.h; model exchange and co-simulation):
 *
 *     x' = A x + B_eff(t) u,        y = C x + D u,
 *     B_eff(t) = B                                  for t <  fault_onset_time,
 *     B_eff(t) = B with column i scaled by (1 - Z)  for t >= fault_onset_time,
 *
 * i = fault_surface (1-based, 0 = no fault), Z = fault_degree in [0, 1] (seed
 * paper eq. 17: x' = A x + B u + b_i mu_i, mu_i = -Z u_i).  The damage enters
 * as a scaling of input i in the dynamics, so B_eff u = B u_eff with
 * u_eff = u except u_eff[i] = (1 - Z) u[i]; the direct feedthrough D u is not
 * scaled (D is zero for the packaged aircraft models).  A second fault
 * (fault2_*) acts the same way on another input.
 *
 * The state machines, value references, types, logging and FMU states are the
 * glue's; this file holds the physics and the plant's own checks.  Dimensions come
 * from config.h, the nominal matrices, ranges, names and the variable table from
 * model.c, the value-reference layout from model_interface.h.
 *
 * Co-simulation integrates EXACTLY under a zero-order hold of the inputs:
 *
 *     x(t+h) = Phi x(t) + Gamma u_eff,   Phi = e^{A h},  Gamma = int_0^h e^{A s} ds B,
 *
 * both read off the exponential of the augmented matrix [[A, B], [0, 0]] h,
 * which is [[Phi, Gamma], [0, I]].  The exponential is the scaling-and-squaring
 * Pade(13) method of Higham (SIAM J. Matrix Anal. Appl. 26(4), 2005): with the
 * scaling chosen so that ||M / 2^s||_1 <= theta_13 = 5.37, the Pade truncation
 * error is a backward error below the unit roundoff 2^-53; what remains is
 * round-off of the LU solve and the s squarings (tests/test_plant_fmu.py compares
 * with scipy.linalg.expm).  Phi and Gamma are cached per step size in the
 * instance's scratch (no part of an FMU state) and recomputed when h, A or B change.
 * A fault onset strictly inside a step splits the step at the onset into two
 * exact sub-steps.
 *
 * Model exchange returns der(x) = A x + B_eff(time) u and announces the fault
 * onset as a time event so the integrator restarts at the discontinuity.
 *
 * Refused (fmi2Error, logged by the glue or here): a value that is not finite, Z
 * outside [0, 1], a surface out of range or twice the same, an input outside its
 * plausible range plant_u_min..plant_u_max, an entry of A or B beyond
 * PLANT_MAX_MATRIX_ENTRY in magnitude, a delay out of range (or any delay in
 * model exchange), and a diverging state: one with a non-finite component or a
 * component larger than PLANT_STATE_BOUND in magnitude.  A co-simulation step
 * that would produce one is rejected (the state stays at the start of the step),
 * model exchange refuses such states and non-finite derivatives, so an unstable
 * or overdriven plant is reported when it diverges instead of returning inf and
 * nan as values.  fmi2GetReal refuses to return a derivative or an output that is
 * not finite (glue_model_check_get), naming its largest term.
 *
 * The matrix-entry bound (PLANT_MAX_MATRIX_ENTRY = MAX_MODEL_ENTRY = 1e100, the limit
 * of a model file's entries, declared as the min/max of A[i,j] and B[i,j]): no
 * aircraft's coefficient comes near it (fast actuator poles are ~1e4 1/s, a rate of
 * 1e100 1/s is a time constant of 1e-100 s), and within it every term A_ij x_j of a
 * state within PLANT_STATE_BOUND = 1e150 is at most 1e250, so A x is finite for every
 * state the plant accepts; an FMU accepts exactly the matrices a model file can hold.
 */

#include <float.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fmi2_glue.h"
#include "model_interface.h"

#define NX PLANT_NX
#define NU PLANT_NU
#define NY PLANT_NY
#define NAUG (PLANT_NX + PLANT_NU) /* size of the augmented matrix [[A, B], [0, 0]] */
#define RING (PLANT_MAX_DELAY_STEPS + 1)

#if GLUE_N_STATES != PLANT_NX || GLUE_N_VARIABLES != PLANT_VR_INTEGER_END
#error "glue_config.h and config.h describe different plants"
#endif

/* Everything that defines where the simulation is: plain data without pointers, so
 * an FMU state is a copy of it (with the glue's state machine). */
struct GlueModel {
    double time;
    double x[NX];
    double u[NU];
    double x0[NX];
    double A[NX * NX];
    double B[NX * NU];
    int fault_surface;       /* 0 = no fault, 1..NU = damaged input */
    double fault_degree;     /* Z in [0, 1] */
    double fault_onset_time; /* s */
    int fault2_surface;      /* a second damaged input (double fault), 0 = none */
    double fault2_degree;
    double fault2_onset_time;
    double sensor_bias[NY];  /* added to the measured outputs */
    int delay_steps[NY];     /* measurement delay of each output, communication steps */
    long long steps_done;    /* communication steps since initialization */
    /* the undelayed outputs at the start of the last RING steps: slot k % RING holds
     * the output of communication point k */
    double y_hist[RING * NY];
};

/* Zero-order-hold step matrices for one step size, with the A and B they were
 * computed from: the cache is valid exactly when h, A and B are unchanged, so a
 * restored state needs no invalidation and a rollback continues bit-identically. */
typedef struct {
    int valid;
    double h;
    double A[NX * NX];
    double B[NX * NU];
    double Phi[NX * NX];
    double Gamma[NX * NU];
} ZohCache;

/* Work space of the matrix exponential (in the scratch, not on the stack, so large
 * models do not overflow the host's stack). */
typedef struct {
    double M[NAUG * NAUG], M2[NAUG * NAUG], M4[NAUG * NAUG], M6[NAUG * NAUG];
    double U[NAUG * NAUG], V[NAUG * NAUG], T[NAUG * NAUG], E[NAUG * NAUG];
    int pivot[NAUG];
} ExpmWork;

typedef struct {
    ZohCache zoh;
    ExpmWork work;
} Scratch;

/* ------------------------------------------------------------------------ */
/* Plant equations                                                          */
/* ------------------------------------------------------------------------ */

/* Time tolerance for "the onset is at this communication point": a few ulps of
 * the times involved, so that an onset on the step grid does not split a step
 * into a sub-step of 1e-17 s because of how the master accumulates time. */
static double time_tolerance(double t, double t_other)
{
    double scale = fmax(1.0, fmax(fabs(t), fabs(t_other)));
    return 64.0 * DBL_EPSILON * scale;
}

/* Fault f = 0 is (fault_surface, fault_degree, fault_onset_time), f = 1 the second. */
static int surface_of(const GlueModel *d, int f) { return f ? d->fault2_surface : d->fault_surface; }
static double degree_of(const GlueModel *d, int f) { return f ? d->fault2_degree : d->fault_degree; }
static double onset_of(const GlueModel *d, int f)
{
    return f ? d->fault2_onset_time : d->fault_onset_time;
}

static int fault_defined(const GlueModel *d, int f)
{
    return surface_of(d, f) > 0 && degree_of(d, f) != 0.0;
}

/* Is damage f acting at time t? */
static int fault_active(const GlueModel *d, int f, double t)
{
    return fault_defined(d, f) && t >= onset_of(d, f) - time_tolerance(t, onset_of(d, f));
}

/* The faults acting at time t, as bits (1 = the first, 2 = the second). */
static int active_faults(const GlueModel *d, double t)
{
    return fault_active(d, 0, t) | (fault_active(d, 1, t) << 1);
}

/* Inputs as seen by the dynamics: each damaged input i scaled by (1 - Z) once its
 * damage acts (B_eff u = B u_eff). */
static void effective_inputs(const GlueModel *d, int damaged, double *u_eff)
{
    memcpy(u_eff, d->u, sizeof d->u);
    for (int f = 0; f < 2; ++f)
        if (damaged & (1 << f)) u_eff[surface_of(d, f) - 1] *= 1.0 - degree_of(d, f);
}

/* Index of the first diverging component of x (non-finite or beyond the
 * bound), or -1. */
static int diverging_state(const double *x)
{
    for (int i = 0; i < NX; ++i)
        if (!isfinite(x[i]) || fabs(x[i]) > PLANT_STATE_BOUND) return i;
    return -1;
}

static void compute_outputs(const GlueModel *d, double *y)
{ /* undelayed, unbiased: C x + D u */
    for (int i = 0; i < NY; ++i) {
        double s = 0.0;
        for (int j = 0; j < NX; ++j) s += plant_C[i * NX + j] * d->x[j];
        for (int j = 0; j < NU; ++j) s += plant_D[i * NU + j] * d->u[j];
        y[i] = s;
    }
}

/* The measured outputs: output j of the communication point delay_steps[j] back (0
 * before the first: the plant at rest), plus its bias. */
static void measured_outputs(const GlueModel *d, double *y)
{
    compute_outputs(d, y);
    for (int j = 0; j < NY; ++j) {
        if (d->delay_steps[j] > 0) {
            long long k = d->steps_done - d->delay_steps[j];
            y[j] = k < 0 ? 0.0 : d->y_hist[(k % RING) * NY + j];
        }
        y[j] += d->sensor_bias[j];
    }
}

static void compute_derivatives(const GlueModel *d, double *dx)
{
    double u_eff[NU];
    effective_inputs(d, active_faults(d, d->time), u_eff);
    for (int i = 0; i < NX; ++i) {
        double s = 0.0;
        for (int j = 0; j < NX; ++j) s += d->A[i * NX + j] * d->x[j];
        for (int j = 0; j < NU; ++j) s += d->B[i * NU + j] * u_eff[j];
        dx[i] = s;
    }
}

/* ------------------------------------------------------------------------ */
/* Matrix exponential: scaling and squaring with the [13/13] Pade approximant */
/* ------------------------------------------------------------------------ */

static void mat_mul(const double *X, const double *Y, double *Z, int n)
{
    for (int i = 0; i < n; ++i) {
        for (int j = 0; j < n; ++j) Z[i * n + j] = 0.0;
        for (int k = 0; k < n; ++k) {
            double xik = X[i * n + k];
            if (xik == 0.0) continue;
            for (int j = 0; j < n; ++j) Z[i * n + j] += xik * Y[k * n + j];
        }
    }
}

/* The 1-norm (largest column sum) of a rows x cols matrix. */
static double norm1(const double *X, int rows, int cols)
{
    double best = 0.0;
    for (int j = 0; j < cols; ++j) {
        double s = 0.0;
        for (int i = 0; i < rows; ++i) s += fabs(X[i * cols + j]);
        if (s > best) best = s;
    }
    return best;
}

/* Solve Q R = P for R in place of P (n right-hand sides), LU with partial
 * pivoting; Q is overwritten.  Returns 0 if Q is numerically singular. */
static int solve_in_place(double *Q, double *P, int *pivot, int n)
{
    for (int k = 0; k < n; ++k) {
        int p = k;
        double big = fabs(Q[k * n + k]);
        for (int i = k + 1; i < n; ++i)
            if (fabs(Q[i * n + k]) > big) { big = fabs(Q[i * n + k]); p = i; }
        if (big == 0.0 || !isfinite(big)) return 0;
        pivot[k] = p;
        if (p != k) {
            for (int j = 0; j < n; ++j) {
                double t = Q[k * n + j]; Q[k * n + j] = Q[p * n + j]; Q[p * n + j] = t;
                t = P[k * n + j]; P[k * n + j] = P[p * n + j]; P[p * n + j] = t;
            }
        }
        for (int i = k + 1; i < n; ++i) {
            double l = Q[i * n + k] / Q[k * n + k];
            if (l == 0.0) continue;
            Q[i * n + k] = l;
            for (int j = k + 1; j < n; ++j) Q[i * n + j] -= l * Q[k * n + j];
            for (int j = 0; j < n; ++j) P[i * n + j] -= l * P[k * n + j];
        }
    }
    for (int k = n - 1; k >= 0; --k) {
        for (int j = 0; j < n; ++j) {
            double s = P[k * n + j];
            for (int i = k + 1; i < n; ++i) s -= Q[k * n + i] * P[i * n + j];
            P[k * n + j] = s / Q[k * n + k];
        }
    }
    return 1;
}

/* E = e^{M}, n x n; M is destroyed (scaled).  Returns 0 on failure (a
 * non-finite entry or a singular denominator). */
static int expm_pade13(ExpmWork *w, double *M, double *E, int n)
{
    /* Coefficients of the [13/13] Pade approximant of e^x and the largest
     * 1-norm for which its backward error is below 2^-53 (Higham 2005). */
    static const double b[14] = {
        64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
        129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0,
        1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0};
    const double theta13 = 5.371920351148152;
    const int nn = n * n;
    double norm = norm1(M, n, n);
    int s = 0;

    if (!isfinite(norm)) return 0;
    if (norm > theta13) {
        s = (int)ceil(log2(norm / theta13));
        if (s > 1000) return 0;
        double scale = ldexp(1.0, -s); /* exact: a power of two */
        for (int k = 0; k < nn; ++k) M[k] *= scale;
    }
    mat_mul(M, M, w->M2, n);
    mat_mul(w->M2, w->M2, w->M4, n);
    mat_mul(w->M4, w->M2, w->M6, n);

    /* U = M [M6 (b13 M6 + b11 M4 + b9 M2) + b7 M6 + b5 M4 + b3 M2 + b1 I]
     * V =    M6 (b12 M6 + b10 M4 + b8 M2) + b6 M6 + b4 M4 + b2 M2 + b0 I */
    for (int k = 0; k < nn; ++k) w->T[k] = b[13] * w->M6[k] + b[11] * w->M4[k] + b[9] * w->M2[k];
    mat_mul(w->M6, w->T, w->U, n);
    for (int k = 0; k < nn; ++k) w->U[k] += b[7] * w->M6[k] + b[5] * w->M4[k] + b[3] * w->M2[k];
    for (int i = 0; i < n; ++i) w->U[i * n + i] += b[1];
    mat_mul(M, w->U, w->T, n);
    memcpy(w->U, w->T, sizeof(double) * nn);

    for (int k = 0; k < nn; ++k) w->T[k] = b[12] * w->M6[k] + b[10] * w->M4[k] + b[8] * w->M2[k];
    mat_mul(w->M6, w->T, w->V, n);
    for (int k = 0; k < nn; ++k) w->V[k] += b[6] * w->M6[k] + b[4] * w->M4[k] + b[2] * w->M2[k];
    for (int i = 0; i < n; ++i) w->V[i * n + i] += b[0];

    /* r = (V - U)^{-1} (V + U) */
    for (int k = 0; k < nn; ++k) {
        double vk = w->V[k], uk = w->U[k];
        w->T[k] = vk - uk;  /* denominator */
        E[k] = vk + uk;     /* numerator, overwritten by the solution */
    }
    if (!solve_in_place(w->T, E, w->pivot, n)) return 0;

    for (int k = 0; k < s; ++k) {
        mat_mul(E, E, w->T, n);
        memcpy(E, w->T, sizeof(double) * nn);
    }
    for (int k = 0; k < nn; ++k)
        if (!isfinite(E[k])) return 0;
    return 1;
}


/* The index of the entry of v[0..n) largest in magnitude (a NaN first). */
static int largest_entry(const double *v, int n)
{
    int best = 0;
    for (int k = 0; k < n; ++k) {
        if (isnan(v[k])) return k;
        if (fabs(v[k]) > fabs(v[best])) best = k;
    }
    return best;
}

/* Phi = e^{A h}, Gamma = int_0^h e^{A s} ds B from the exponential of the
 * augmented matrix.  Returns 0 (and logs) on failure. */
static int zoh_matrices(GlueInstance *inst, const GlueModel *d, double h, double *Phi,
                        double *Gamma)
{
    ExpmWork *w = &((Scratch *)glue_scratch(inst))->work;
    memset(w->M, 0, sizeof w->M);
    for (int i = 0; i < NX; ++i) {
        for (int j = 0; j < NX; ++j) w->M[i * NAUG + j] = d->A[i * NX + j] * h;
        for (int j = 0; j < NU; ++j) w->M[i * NAUG + NX + j] = d->B[i * NU + j] * h;
    }
    if (!expm_pade13(w, w->M, w->E, NAUG)) {
        int k = largest_entry(d->A, NX * NX), g = 0;
        double norm_a = norm1(d->A, NX, NX);
        for (int i = 1; i < NX; ++i)
            if (d->A[i * NX + i] > d->A[g * NX + g]) g = i;
        glue_log(inst, fmi2Error, "fmi2DoStep: the step matrices e^{A h} overflow (or cannot "
                 "be computed) for h = %.16g s: ||A||_1 = %.6g 1/s (its largest entry A[%d,%d] "
                 "= %.16g, its most positive diagonal entry A[%d,%d] = %.16g), ||A||_1 h = "
                 "%.6g, ||B||_1 = %.6g: a mode of A grows beyond the range of a double over "
                 "one step; check A (an absurd or unstable entry) or use a smaller "
                 "communication step", h, norm_a, k / NX + 1, k % NX + 1, d->A[k], g + 1, g + 1,
                 d->A[g * NX + g], norm_a * h, norm1(d->B, NX, NU));
        return 0;
    }
    for (int i = 0; i < NX; ++i) {
        for (int j = 0; j < NX; ++j) Phi[i * NX + j] = w->E[i * NAUG + j];
        for (int j = 0; j < NU; ++j) Gamma[i * NU + j] = w->E[i * NAUG + NX + j];
    }
    return 1;
}

/* x <- Phi x + Gamma u_eff */
static void zoh_apply(GlueModel *d, const double *Phi, const double *Gamma, int damaged)
{
    double u_eff[NU], x_new[NX];
    effective_inputs(d, damaged, u_eff);
    for (int i = 0; i < NX; ++i) {
        double s = 0.0;
        for (int j = 0; j < NX; ++j) s += Phi[i * NX + j] * d->x[j];
        for (int j = 0; j < NU; ++j) s += Gamma[i * NU + j] * u_eff[j];
        x_new[i] = s;
    }
    memcpy(d->x, x_new, sizeof x_new);
}


/* One exact ZOH sub-step of length h over which the fault does not switch;
 * uses the cache when h, A and B match it. */
static int zoh_substep(GlueInstance *inst, GlueModel *d, double h, int damaged, int use_cache)
{
    ZohCache *z = &((Scratch *)glue_scratch(inst))->zoh;
    if (use_cache) {
        if (!(z->valid && z->h == h && memcmp(z->A, d->A, sizeof z->A) == 0 &&
              memcmp(z->B, d->B, sizeof z->B) == 0)) {
            z->valid = 0;
            if (!zoh_matrices(inst, d, h, z->Phi, z->Gamma)) return 0;
            z->h = h;
            memcpy(z->A, d->A, sizeof z->A);
            memcpy(z->B, d->B, sizeof z->B);
            z->valid = 1;
            glue_log(inst, fmi2OK, "computed the step matrices for h = %.16g s", h);
        }
        zoh_apply(d, z->Phi, z->Gamma, damaged);
    } else {
        double Phi[NX * NX], Gamma[NX * NU];
        if (!zoh_matrices(inst, d, h, Phi, Gamma)) return 0;
        zoh_apply(d, Phi, Gamma, damaged);
    }
    return 1;
}

/* x from t to t_end exactly: one cached step, or sub-steps split at the fault onsets
 * strictly inside the step (not cached: one-off lengths).  Returns 0 on failure. */
static int integrate_step(GlueInstance *inst, GlueModel *d, double t, double t_end, double h)
{
    double cuts[3];
    int nc = 0;
    for (int f = 0; f < 2; ++f) {
        double on = onset_of(d, f);
        if (fault_defined(d, f) && !fault_active(d, f, t) &&
            on < t_end - time_tolerance(t_end, on)) {
            int k = nc++;
            while (k > 0 && cuts[k - 1] > on) { cuts[k] = cuts[k - 1]; --k; } /* sorted */
            cuts[k] = on;
        }
    }
    if (nc == 0) return zoh_substep(inst, d, h, active_faults(d, t), 1);
    cuts[nc] = t_end;
    {
        double from = t;
        for (int k = 0; k <= nc; ++k) {
            if (cuts[k] <= from) continue; /* two onsets at the same time */
            glue_log(inst, fmi2OK, "t = %.16g s: fault onset inside the step, split: sub-step "
                     "of %.16g s up to %.16g s", from, cuts[k] - from, cuts[k]);
            if (!zoh_substep(inst, d, cuts[k] - from, active_faults(d, from), 0)) return 0;
            from = cuts[k];
        }
    }
    return 1;
}

/* ------------------------------------------------------------------------ */
/* Values                                                                   */
/* ------------------------------------------------------------------------ */

size_t glue_model_size(void) { return sizeof(GlueModel); }
size_t glue_model_scratch_size(void) { return sizeof(Scratch); }

void glue_model_reset(GlueModel *d)
{
    memset(d, 0, sizeof *d);
    memcpy(d->A, plant_A, sizeof d->A);
    memcpy(d->B, plant_B, sizeof d->B);
    memcpy(d->u, plant_u_start, sizeof d->u); /* the start values of modelDescription.xml */
    d->fault_surface = plant_fault_surface_start;
    d->fault_degree = plant_fault_degree_start;
    d->fault_onset_time = plant_fault_onset_start;
    d->fault2_surface = plant_fault2_surface_start;
    d->fault2_degree = plant_fault2_degree_start;
    d->fault2_onset_time = plant_fault2_onset_start;
    memcpy(d->delay_steps, plant_delay_steps_start, sizeof d->delay_steps);
    /* x0 = 0, time 0 */
}

void glue_model_start(GlueModel *d, double start_time) { d->time = start_time; }

/* The stored Real of a value reference, or NULL (outputs and derivatives are computed,
 * Integers are ints). */
static double *real_slot(GlueModel *d, unsigned vr)
{
    if (vr < PLANT_VR_Y) return &d->u[vr - PLANT_VR_U];
    if (vr >= PLANT_VR_X && vr < PLANT_VR_DERX) return &d->x[vr - PLANT_VR_X];
    if (vr >= PLANT_VR_X0 && vr < PLANT_VR_FAULT_DEGREE) return &d->x0[vr - PLANT_VR_X0];
    if (vr == PLANT_VR_FAULT_DEGREE) return &d->fault_degree;
    if (vr == PLANT_VR_FAULT_ONSET_TIME) return &d->fault_onset_time;
    if (vr >= PLANT_VR_A && vr < PLANT_VR_B) return &d->A[vr - PLANT_VR_A];
    if (vr >= PLANT_VR_B && vr < PLANT_VR_SENSOR_BIAS) return &d->B[vr - PLANT_VR_B];
    if (vr >= PLANT_VR_SENSOR_BIAS && vr < PLANT_VR_FAULT2_DEGREE)
        return &d->sensor_bias[vr - PLANT_VR_SENSOR_BIAS];
    if (vr == PLANT_VR_FAULT2_DEGREE) return &d->fault2_degree;
    if (vr == PLANT_VR_FAULT2_ONSET_TIME) return &d->fault2_onset_time;
    return NULL;
}

/* The Integer variable of a value reference, or NULL. */
static int *integer_slot(GlueModel *d, unsigned vr)
{
    if (vr == PLANT_VR_FAULT_SURFACE) return &d->fault_surface;
    if (vr == PLANT_VR_FAULT2_SURFACE) return &d->fault2_surface;
    if (vr >= PLANT_VR_DELAY_STEPS && vr < PLANT_VR_INTEGER_END)
        return &d->delay_steps[vr - PLANT_VR_DELAY_STEPS];
    return NULL;
}

/* Getting is harmless in every state: outputs and derivatives are functions of the
 * current data (before initialization: of x0 and u). */
double glue_model_get(const GlueModel *m, unsigned vr)
{
    GlueModel *d = (GlueModel *)m; /* the slots are only read here */
    double v[NX > NY ? NX : NY];
    if (vr >= PLANT_VR_Y && vr < PLANT_VR_X) {
        measured_outputs(d, v);
        return v[vr - PLANT_VR_Y];
    }
    if (vr >= PLANT_VR_DERX && vr < PLANT_VR_X0) {
        compute_derivatives(d, v);
        return v[vr - PLANT_VR_DERX];
    }
    return vr >= PLANT_VR_REAL_END ? (double)*integer_slot(d, vr) : *real_slot(d, vr);
}

const char *glue_model_get_string(const GlueModel *m, unsigned vr)
{
    (void)m; (void)vr;  /* the plant has no String (the glue refuses every reference) */
    return "";
}

/* The term of row `row` of M v (n columns) largest in magnitude, as "M[i,j] = m times
 * v[j] (name) = value" into text; returns its magnitude. */
static double largest_term(const char *m_name, const double *M, int row, int n,
                           const char *v_name, const double *v, const char *const *names,
                           char *text, size_t size)
{
    int best = 0;
    for (int j = 1; j < n; ++j)
        if (fabs(M[row * n + j] * v[j]) > fabs(M[row * n + best] * v[best])) best = j;
    snprintf(text, size, "%s[%d,%d] = %.16g times %s[%d] (%s) = %.16g", m_name, row + 1,
             best + 1, M[row * n + best], v_name, best + 1, names[best], v[best]);
    return fabs(M[row * n + best] * v[best]);
}

/* The largest term of row `row` of M x + N u (M: NX columns, N: NU columns). */
static void largest_row_term(const GlueModel *d, const char *m_name, const double *M,
                             const char *n_name, const double *N, int row, char *text,
                             size_t size)
{
    char by_x[256], by_u[256];
    double tx = largest_term(m_name, M, row, NX, "x", d->x, plant_state_names, by_x,
                             sizeof by_x);
    double tu = largest_term(n_name, N, row, NU, "u", d->u, plant_input_names, by_u,
                             sizeof by_u);
    snprintf(text, size, "%s", tu > tx ? by_u : by_x);
}

/* Why der(x[i]) = value (not finite) is refused: its largest term. */
static int derivative_problem(const GlueModel *d, int i, double value, char *why, size_t size)
{
    char term[512];
    largest_row_term(d, "A", d->A, "B", d->B, i, term, sizeof term);
    return snprintf(why, size, "der(x[%d]) (of %s) = %g is not finite at t = %.16g s: A x + "
                    "B u overflows, its largest term is %s; the value is not returned", i + 1,
                    plant_state_names[i], value, d->time, term), 1;
}

/* Why the measured output y[k] = value (not finite) is refused. */
static int output_problem(const GlueModel *d, int k, double value, char *why, size_t size)
{
    char term[512];
    double y[NY];
    compute_outputs(d, y);
    if (d->delay_steps[k] > 0 || isfinite(y[k]))  /* the sum with the bias overflows */
        return snprintf(why, size, "y[%d] = %g is not finite at t = %.16g s: the output (%d "
                        "communication steps back) plus sensor_bias[%d] = %.16g overflows; "
                        "the value is not returned", k + 1, value, d->time,
                        d->delay_steps[k], k + 1, d->sensor_bias[k]), 1;
    largest_row_term(d, "C", plant_C, "D", plant_D, k, term, sizeof term);
    return snprintf(why, size, "y[%d] = %g is not finite at t = %.16g s: C x + D u overflows, "
                    "its largest term is %s; the value is not returned", k + 1, value,
                    d->time, term), 1;
}

/* No derivative or output that is not finite leaves the FMU (every stored Real is
 * finite: refused when set). */
int glue_model_check_get(const GlueModel *m, unsigned vr, double v, char *why, size_t size)
{
    if (isfinite(v) || vr >= PLANT_VR_REAL_END)
        return 0;
    if (vr >= PLANT_VR_Y && vr < PLANT_VR_X)
        return output_problem(m, (int)(vr - PLANT_VR_Y), v, why, size);
    if (vr >= PLANT_VR_DERX && vr < PLANT_VR_X0)
        return derivative_problem(m, (int)(vr - PLANT_VR_DERX), v, why, size);
    return snprintf(why, size, "%s = %g is not finite; the value is not returned",
                    glue_variables[vr].name, v), 1;
}

/* Store a value the plant accepted. */
static void set_value(GlueModel *d, unsigned vr, double value)
{
    if (vr >= PLANT_VR_REAL_END) {
        *integer_slot(d, vr) = (int)value;
        return;
    }
    *real_slot(d, vr) = value;
    if (vr >= PLANT_VR_X0 && vr < PLANT_VR_FAULT_DEGREE)
        d->x[vr - PLANT_VR_X0] = value; /* before initialization ends, x is x0 */
}

void glue_model_set_input(GlueModel *m, unsigned vr, double value) { set_value(m, vr, value); }

fmi2Status glue_model_set_parameter(GlueModel *m, GlueInstance *inst, unsigned vr,
                                    double value)
{
    (void)inst; /* checked by glue_model_check_values */
    set_value(m, vr, value);
    return fmi2OK;
}

/* The plant has no error_message variable and counts no refused steps: the logger
 * says why. */
void glue_model_set_message(GlueModel *m, const char *text) { (void)m; (void)text; }
void glue_model_step_refused(GlueModel *m) { (void)m; }

/* Why a Real value is refused (0: it is not). */
static int real_problem(unsigned vr, double value, char *why, size_t size)
{
    const char *name = glue_variables[vr].name;
    if (!isfinite(value))
        return snprintf(why, size, "%s = %g is not a finite number; the value is rejected",
                        name, value), 1;
    if (vr < PLANT_VR_Y && !(value >= plant_u_min[vr] && value <= plant_u_max[vr]))
        return snprintf(why, size, "input %s (%s) = %.16g is outside its plausible range "
                        "[%.16g, %.16g] (min/max in modelDescription.xml); the value is "
                        "rejected", name, plant_input_names[vr], value, plant_u_min[vr],
                        plant_u_max[vr]), 1;
    if (vr >= PLANT_VR_A && vr < PLANT_VR_SENSOR_BIAS && fabs(value) > PLANT_MAX_MATRIX_ENTRY)
        return snprintf(why, size, "%s = %.16g is beyond %g in magnitude, the range of a "
                        "plant-matrix entry (min/max in modelDescription.xml, the limit of a "
                        "model file's entries): no aircraft's coefficient comes near it (fast "
                        "actuator poles are ~1e4 1/s), and within it A x stays finite for "
                        "every state within the bound %g; the value is rejected", name, value,
                        PLANT_MAX_MATRIX_ENTRY, PLANT_STATE_BOUND), 1;
    if (vr >= PLANT_VR_X0 && vr < PLANT_VR_FAULT_DEGREE && fabs(value) > PLANT_STATE_BOUND)
        return snprintf(why, size, "%s (initial value of %s) = %.16g exceeds the state bound "
                        "%g of a non-diverging state; the value is rejected", name,
                        plant_state_names[vr - PLANT_VR_X0], value, PLANT_STATE_BOUND), 1;
    if ((vr == PLANT_VR_FAULT_DEGREE || vr == PLANT_VR_FAULT2_DEGREE) &&
        !(value >= 0.0 && value <= 1.0))
        return snprintf(why, size, "%s = %.16g is outside [0, 1] (the fraction of the "
                        "surface lost: 0 = intact, 1 = surface gone); the value is rejected, "
                        "not clipped", name, value), 1;
    return 0;
}

/* Why an Integer value is refused (0: it is not). */
static int integer_problem(const GlueInstance *inst, unsigned vr, int value, char *why,
                           size_t size)
{
    const char *name = glue_variables[vr].name;
    if (vr < PLANT_VR_DELAY_STEPS) {
        if (value < 0 || value > NU)
            return snprintf(why, size, "%s = %d is out of range: 0 (no fault) or 1..%d (the "
                            "index of the damaged input u[i]); the value is rejected", name,
                            value, NU), 1;
        return 0;
    }
    if (value < 0 || value > PLANT_MAX_DELAY_STEPS)
        return snprintf(why, size, "%s = %d is out of range 0..%d (communication steps); the "
                        "value is rejected", name, value, PLANT_MAX_DELAY_STEPS), 1;
    if (value != 0 && glue_is_model_exchange(inst))
        return snprintf(why, size, "%s = %d: a delay in communication steps needs "
                        "co-simulation; model exchange has no communication step", name,
                        value), 1;
    return 0;
}

/* Every value checked on a copy, the surfaces once all are set: a call is taken or
 * refused as a whole. */
int glue_model_check_values(GlueModel *m, GlueInstance *inst,
                            const fmi2ValueReference vr[], size_t nvr, const void *values,
                            GlueType type, char *why, size_t size)
{
    GlueModel next = *m;
    for (size_t k = 0; k < nvr; ++k) {
        double v = glue_value(values, type, k);
        if (type == GLUE_REAL ? real_problem(vr[k], v, why, size)
                              : integer_problem(inst, vr[k], (int)v, why, size))
            return 1;
        set_value(&next, vr[k], v);
    }
    if (next.fault_surface > 0 && next.fault_surface == next.fault2_surface)
        return snprintf(why, size, "fault_surface = fault2_surface = %d: a double fault needs "
                        "two different surfaces; the values are rejected",
                        next.fault_surface), 1;
    return 0;
}

/* ------------------------------------------------------------------------ */
/* Co-simulation                                                            */
/* ------------------------------------------------------------------------ */

void glue_model_failed(GlueModel *m) { (void)m; }  /* GLUE_ERROR_STATE 0: never */

int glue_model_initialized(const GlueModel *m, char *why, size_t size)
{
    (void)m; (void)why; (void)size;  /* a refused value is never taken: nothing to wait for */
    return 1;
}

int glue_model_step_allowed(const GlueModel *m, double h, char *why, size_t size)
{
    (void)m;
    if (h > 0.0 && isfinite(h))
        return 1;
    snprintf(why, size, "communicationStepSize = %g must be a positive finite number", h);
    return 0;
}

/* The index of the first output that is not finite (or -1); k: the largest state. */
static int bad_output(const GlueModel *d, int *k)
{
    double y[NY];
    compute_outputs(d, y);
    *k = 0;
    for (int j = 1; j < NX; ++j)
        if (fabs(d->x[j]) > fabs(d->x[*k])) *k = j;
    for (int i = 0; i < NY; ++i)
        if (!isfinite(y[i])) return i;
    return -1;
}

/* Whether the state after the step from t to t_end is one to keep (else logged). */
static int step_result_ok(GlueInstance *inst, const GlueModel *d, double t, double t_end)
{
    int bad = diverging_state(d->x), k;
    if (bad >= 0) {
        glue_log(inst, fmi2Error, "fmi2DoStep: the plant diverges: over the step from t = "
                 "%.16g s to t = %.16g s the state x[%d] (%s) would become %.16g (not finite "
                 "or beyond the bound %g); the step is rejected and the state stays at "
                 "t = %.16g s (an unstable plant, e.g. a perturbed A, or an input too large)",
                 t, t_end, bad + 1, plant_state_names[bad], d->x[bad], PLANT_STATE_BOUND, t);
        return 0;
    }
    /* a bounded state can still give a non-finite output through a huge C or D */
    bad = bad_output(d, &k);
    if (bad >= 0) {
        double y[NY];
        compute_outputs(d, y);
        glue_log(inst, fmi2Error, "fmi2DoStep: over the step from t = %.16g s to t = %.16g s "
                 "the output y[%d] would become %g (not finite; largest state x[%d] (%s) = "
                 "%.16g); the step is rejected and the state stays at t = %.16g s", t, t_end,
                 bad + 1, y[bad], k + 1, plant_state_names[k], d->x[k], t);
        return 0;
    }
    return 1;
}

fmi2Status glue_model_do_step(GlueModel *d, GlueInstance *inst, double t, double h)
{
    double t_end = t + h, x_saved[NX], y_now[NY];
    memcpy(x_saved, d->x, sizeof x_saved);
    /* the output of this communication point, for the delayed measurements, stored once
     * the step is taken (a refused step's may be non-finite: it would make the state
     * corrupt); the slot it takes held an output older than the longest delay */
    compute_outputs(d, y_now);
    if (!integrate_step(inst, d, t, t_end, h) || !step_result_ok(inst, d, t, t_end)) {
        memcpy(d->x, x_saved, sizeof x_saved);
        return fmi2Error;
    }
    memcpy(&d->y_hist[(d->steps_done % RING) * NY], y_now, sizeof y_now);
    d->time = t_end;
    d->steps_done += 1;
    return fmi2OK;
}

/* ------------------------------------------------------------------------ */
/* FMU state                                                                */
/* ------------------------------------------------------------------------ */

/* The first entry of v[0..n) that is not finite (or -1). */
static int not_finite(const double *v, int n)
{
    for (int k = 0; k < n; ++k)
        if (!isfinite(v[k])) return k;
    return -1;
}

static int bad_surface(int s) { return s < 0 || s > NU; }
static int bad_degree(double z) { return !(z >= 0.0 && z <= 1.0); }

#define CORRUPT(...) return snprintf(why, size, "the state is corrupt: " __VA_ARGS__), 1

int glue_model_check(const GlueModel *d, const GlueInstance *inst, char *why, size_t size)
{
    int k;
    if (bad_surface(d->fault_surface) || bad_surface(d->fault2_surface) ||
        (d->fault2_surface > 0 && d->fault2_surface == d->fault_surface))
        CORRUPT("fault surfaces %d and %d", d->fault_surface, d->fault2_surface);
    if (bad_degree(d->fault_degree) || bad_degree(d->fault2_degree))
        CORRUPT("fault degrees %g and %g", d->fault_degree, d->fault2_degree);
    if (!isfinite(d->time) || !isfinite(d->fault_onset_time) || !isfinite(d->fault2_onset_time))
        CORRUPT("a time is not finite");
    if (d->steps_done < 0)
        CORRUPT("%lld steps done", d->steps_done);
    if ((k = diverging_state(d->x)) >= 0 || (k = diverging_state(d->x0)) >= 0)
        CORRUPT("state x[%d] or x0[%d] is not finite or beyond the bound", k + 1, k + 1);
    for (k = 0; k < NY; ++k)
        if (d->delay_steps[k] < 0 || d->delay_steps[k] > PLANT_MAX_DELAY_STEPS)
            CORRUPT("measurement_delay_steps[%d] = %d", k + 1, d->delay_steps[k]);
    for (k = 0; k < NY; ++k)  /* as a set of the parameter: a delay needs co-simulation */
        if (d->delay_steps[k] != 0 && glue_is_model_exchange(inst))
            CORRUPT("measurement_delay_steps[%d] = %d in a model-exchange instance (a delay in "
                    "communication steps needs co-simulation)", k + 1, d->delay_steps[k]);
    for (k = 0; k < NU; ++k)
        if (!(d->u[k] >= plant_u_min[k] && d->u[k] <= plant_u_max[k]))
            CORRUPT("input u[%d] = %g is outside its range", k + 1, d->u[k]);
    if (not_finite(d->sensor_bias, NY) >= 0 || not_finite(d->y_hist, RING * NY) >= 0 ||
        not_finite(d->A, NX * NX) >= 0 || not_finite(d->B, NX * NU) >= 0)
        CORRUPT("a bias, a delayed output or a plant matrix is not finite");
    if (fabs(d->A[k = largest_entry(d->A, NX * NX)]) > PLANT_MAX_MATRIX_ENTRY)
        CORRUPT("A[%d,%d] = %g is beyond the matrix-entry bound %g", k / NX + 1, k % NX + 1,
                d->A[k], PLANT_MAX_MATRIX_ENTRY);
    if (fabs(d->B[k = largest_entry(d->B, NX * NU)]) > PLANT_MAX_MATRIX_ENTRY)
        CORRUPT("B[%d,%d] = %g is beyond the matrix-entry bound %g", k / NU + 1, k % NU + 1,
                d->B[k], PLANT_MAX_MATRIX_ENTRY);
    return 0;
}

#undef CORRUPT

/* ------------------------------------------------------------------------ */
/* Model exchange                                                           */
/* ------------------------------------------------------------------------ */

void glue_model_set_time(GlueModel *d, double time) { d->time = time; }

void glue_model_get_states(const GlueModel *d, double *x) { memcpy(x, d->x, sizeof d->x); }

int glue_model_set_states(GlueModel *d, const double *x, char *why, size_t size)
{
    int bad = not_finite(x, NX);
    if (bad >= 0)
        return snprintf(why, size, "x[%d] = %g is not finite", bad + 1, x[bad]), 1;
    bad = diverging_state(x);
    if (bad >= 0)
        return snprintf(why, size, "the plant diverges: at t = %.16g s the state x[%d] (%s) = "
                        "%.16g is beyond the bound %g; the state is rejected", d->time,
                        bad + 1, plant_state_names[bad], x[bad], PLANT_STATE_BOUND), 1;
    memcpy(d->x, x, sizeof d->x);
    return 0;
}

int glue_model_derivatives(const GlueModel *d, double *dx, char *why, size_t size)
{
    int i;
    compute_derivatives(d, dx);
    i = not_finite(dx, NX);
    return i < 0 ? 0 : derivative_problem(d, i, dx[i], why, size);
}

/* An onset makes der(x) jump: the next one while it lies ahead. */
void glue_model_next_time_event(const GlueModel *d, GlueInstance *inst, int *defined,
                                double *time)
{
    for (int f = 0; f < 2; ++f) {
        if (fault_defined(d, f) && !fault_active(d, f, d->time) &&
            (!*defined || onset_of(d, f) < *time)) {
            *defined = 1;
            *time = onset_of(d, f);
        }
        if (fault_active(d, f, d->time))
            glue_log(inst, fmi2OK, "t = %.16g s: damage of degree %g acts on input u[%d] "
                     "(onset %.16g s)", d->time, degree_of(d, f), surface_of(d, f),
                     onset_of(d, f));
    }
}
