/*
 * fmi2_linear_plant.c -- generic FMI 2.0 glue (Model Exchange and Co-Simulation)
 * for a linear time-invariant plant with one control-surface damage fault:
 *
 *     x' = A x + B_eff(t) u,        y = C x + D u,
 *     B_eff(t) = B                                  for t <  fault_onset_time,
 *     B_eff(t) = B with column i scaled by (1 - Z)  for t >= fault_onset_time,
 *
 * i = fault_surface (1-based, 0 = no fault), Z = fault_degree in [0, 1] (seed
 * paper eq. 17: x' = A x + B u + b_i mu_i, mu_i = -Z u_i).  The damage enters
 * as a scaling of input i in the dynamics, so B_eff u = B u_eff with
 * u_eff = u except u_eff[i] = (1 - Z) u[i]; the direct feedthrough D u is not
 * scaled (D is zero for the packaged aircraft models).
 *
 * Nothing in this file is model specific: dimensions and the GUID come from
 * config.h, the nominal matrices from model.c, the value-reference layout from
 * model_interface.h.  Variable names exist only in modelDescription.xml; log
 * messages name variables by their structured names ("u[2]", "A[1,3]").
 *
 * Co-simulation integrates EXACTLY under a zero-order hold of the inputs:
 *
 *     x(t+h) = Phi x(t) + Gamma u_eff,   Phi = e^{A h},  Gamma = int_0^h e^{A s} ds B,
 *
 * both read off the exponential of the augmented matrix [[A, B], [0, 0]] h,
 * which is [[Phi, Gamma], [0, I]].  The exponential is the scaling-and-squaring
 * Pade(13) method of Higham (SIAM J. Matrix Anal. Appl. 26(4), 2005): with the
 * scaling chosen so that ||M / 2^s||_1 <= theta_13 = 5.37, the Pade truncation
 * error is a backward error below the unit roundoff 2^-53.  What remains is
 * round-off of the LU solve and the s squarings, of order s * cond * 1e-16:
 * for the packaged plants at h = 0.01 (s = 0) the step matrices agree with
 * scipy.linalg.expm to about 1e-15 relative and a few hundred steps to about
 * 1e-14 relative (measured by tests/test_plant_fmu.py).  Phi and Gamma are
 * cached per step size and recomputed when h, A or B change.  A fault onset
 * strictly inside a step splits the step at the onset into two exact sub-steps.
 *
 * Model exchange returns der(x) = A x + B_eff(time) u and announces the fault
 * onset as a time event (nextEventTimeDefined) so the integrator restarts at
 * the discontinuity.
 *
 * Errors (bad value reference, non-finite value, Z outside [0, 1],
 * fault_surface out of range, an input outside its plausible range
 * plant_u_min..plant_u_max, a diverging state, a call in the wrong state of
 * the FMI 2.0 state machine, h <= 0, a step that does not continue from the
 * last one, ...) return fmi2Error and are always logged through the logger
 * callback with category "logStatusError", whatever the debug-logging setting
 * (FMI 2.0: loggingOn controls debug messages; an error is reported through
 * the logger).  A rejected call changes nothing in the instance; the FMU never
 * aborts the host.
 *
 * A diverging state is one with a non-finite component or a component larger
 * than PLANT_STATE_BOUND in magnitude: a co-simulation step that would produce
 * one is rejected (the state stays at the start of the step), and model
 * exchange refuses such states in fmi2SetContinuousStates and non-finite
 * derivatives in fmi2GetDerivatives, so an unstable or overdriven plant is
 * reported at the time it diverges instead of returning inf and nan as values.
 */

#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model_interface.h"

#define NX PLANT_NX
#define NU PLANT_NU
#define NY PLANT_NY
#define NAUG (PLANT_NX + PLANT_NU) /* size of the augmented matrix [[A, B], [0, 0]] */

/* ------------------------------------------------------------------------ */
/* Instance data                                                            */
/* ------------------------------------------------------------------------ */

/* Modes of the FMI 2.0 state machines, as bits so that each function can name
 * the set of modes it may be called in. */
typedef enum {
    MODE_INSTANTIATED   = 1 << 0,
    MODE_INITIALIZATION = 1 << 1,
    MODE_EVENT          = 1 << 2, /* ME only */
    MODE_CONTINUOUS     = 1 << 3, /* ME only */
    MODE_STEP_COMPLETE  = 1 << 4, /* CS only */
    MODE_TERMINATED     = 1 << 5
} Mode;

#define MODES_ANY (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS | \
                   MODE_STEP_COMPLETE | MODE_TERMINATED)
#define MODES_BEFORE_INIT_DONE (MODE_INSTANTIATED | MODE_INITIALIZATION)

/* Everything that defines where the simulation is.  Plain data without
 * pointers, so an FMU state is a copy of this struct and its serialization is
 * its bytes (plus a header that identifies the model). */
typedef struct {
    int mode;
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
    double y_hist[(PLANT_MAX_DELAY_STEPS + 1) * NY];
} PlantData;

#define RING (PLANT_MAX_DELAY_STEPS + 1)

/* Zero-order-hold step matrices for one step size, with the A and B they were
 * computed from: the cache is valid exactly when h, A and B are unchanged. */
typedef struct {
    int valid;
    double h;
    double A[NX * NX];
    double B[NX * NU];
    double Phi[NX * NX];
    double Gamma[NX * NU];
} ZohCache;

/* Work space of the matrix exponential (kept in the instance, not on the
 * stack, so large models do not overflow the host's stack). */
typedef struct {
    double M[NAUG * NAUG], M2[NAUG * NAUG], M4[NAUG * NAUG], M6[NAUG * NAUG];
    double U[NAUG * NAUG], V[NAUG * NAUG], T[NAUG * NAUG], E[NAUG * NAUG];
    int pivot[NAUG];
} ExpmWork;

typedef struct {
    PlantData d;
    fmi2Type type;
    char instance_name[256];
    fmi2CallbackFunctions callbacks; /* a copy: the host's struct need not outlive the call */
    int logging_on;
    int log_events, log_all;         /* enabled categories when logging is on */
    ZohCache zoh;
    ExpmWork work;
} Instance;

static int *integer_slot(PlantData *d, fmi2ValueReference vr);

/* Header of a serialized FMU state: identifies the model and the layout. */
#define STATE_MAGIC 0x46444650u /* "FDFP" */
#define STATE_VERSION 2u
typedef struct {
    unsigned magic;
    unsigned version;
    unsigned data_size;
    char guid[64];
} StateHeader;

/* ------------------------------------------------------------------------ */
/* Logging                                                                  */
/* ------------------------------------------------------------------------ */

/* Format the message here (the host's logger may or may not expand printf
 * arguments) and pass it with no further arguments.  Messages are written
 * without a percent sign so that a host which formats them again prints the
 * same text. */
static void log_message(Instance *inst, fmi2Status status, const char *category,
                        const char *fmt, ...)
{
    char text[1024];
    va_list args;
    int is_error = status == fmi2Error || status == fmi2Fatal;
    int is_warning = status == fmi2Warning || status == fmi2Discard;
    if (inst == NULL || inst->callbacks.logger == NULL) return;
    if (!is_error) {
        if (!inst->logging_on) return;
        if (!is_warning && strcmp(category, "logEvents") == 0 && !inst->log_events) return;
        if (!is_warning && strcmp(category, "logAll") == 0 && !inst->log_all) return;
    }
    va_start(args, fmt);
    vsnprintf(text, sizeof text, fmt, args);
    va_end(args);
    for (char *c = text; *c; ++c)
        if (*c == '%') *c = ' ';
    inst->callbacks.logger(inst->callbacks.componentEnvironment, inst->instance_name, status,
                           category, text);
}

#define LOG_ERROR(inst, ...) log_message((inst), fmi2Error, "logStatusError", __VA_ARGS__)

static const char *mode_name(int mode)
{
    switch (mode) {
    case MODE_INSTANTIATED: return "instantiated";
    case MODE_INITIALIZATION: return "initialization mode";
    case MODE_EVENT: return "event mode";
    case MODE_CONTINUOUS: return "continuous-time mode";
    case MODE_STEP_COMPLETE: return "step complete";
    case MODE_TERMINATED: return "terminated";
    default: return "unknown mode";
    }
}

/* The instance if `c` is one and it is in one of `allowed` modes; otherwise
 * logs why and returns NULL. */
static Instance *check_call(fmi2Component c, const char *function, int allowed)
{
    Instance *inst = (Instance *)c;
    if (inst == NULL) return NULL;
    if (!(inst->d.mode & allowed)) {
        char modes[256] = "";
        for (int bit = MODE_INSTANTIATED; bit <= MODE_TERMINATED; bit <<= 1) {
            if (!(allowed & bit)) continue;
            if (modes[0]) strncat(modes, ", ", sizeof modes - strlen(modes) - 1);
            strncat(modes, mode_name(bit), sizeof modes - strlen(modes) - 1);
        }
        LOG_ERROR(inst, "%s must not be called in %s (FMI 2.0 state machine; allowed in: %s)",
                  function, mode_name(inst->d.mode), modes);
        return NULL;
    }
    return inst;
}

/* The instance if it is of the given FMU type, else NULL with a message. */
static Instance *check_type(Instance *inst, const char *function, fmi2Type type)
{
    if (inst == NULL) return NULL;
    if (inst->type != type) {
        LOG_ERROR(inst, "%s is a %s function but the instance was instantiated for %s", function,
                  type == fmi2ModelExchange ? "model-exchange" : "co-simulation",
                  inst->type == fmi2ModelExchange ? "model exchange" : "co-simulation");
        return NULL;
    }
    return inst;
}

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
static int surface_of(const PlantData *d, int f) { return f ? d->fault2_surface : d->fault_surface; }
static double degree_of(const PlantData *d, int f) { return f ? d->fault2_degree : d->fault_degree; }
static double onset_of(const PlantData *d, int f)
{
    return f ? d->fault2_onset_time : d->fault_onset_time;
}

static int fault_defined(const PlantData *d, int f)
{
    return surface_of(d, f) > 0 && degree_of(d, f) != 0.0;
}

/* Is damage f acting at time t? */
static int fault_active(const PlantData *d, int f, double t)
{
    return fault_defined(d, f) && t >= onset_of(d, f) - time_tolerance(t, onset_of(d, f));
}

/* The faults acting at time t, as bits (1 = the first, 2 = the second). */
static int active_faults(const PlantData *d, double t)
{
    return fault_active(d, 0, t) | (fault_active(d, 1, t) << 1);
}

/* Inputs as seen by the dynamics: each damaged input i scaled by (1 - Z) once its
 * damage acts (B_eff u = B u_eff). */
static void effective_inputs(const PlantData *d, int damaged, double *u_eff)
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

static void compute_outputs(const PlantData *d, double *y)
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
static void measured_outputs(const PlantData *d, double *y)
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

static void compute_derivatives(const PlantData *d, double *dx)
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

static double norm1(const double *X, int n)
{
    double best = 0.0;
    for (int j = 0; j < n; ++j) {
        double s = 0.0;
        for (int i = 0; i < n; ++i) s += fabs(X[i * n + j]);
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
    double norm = norm1(M, n);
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

/* Phi = e^{A h}, Gamma = int_0^h e^{A s} ds B from the exponential of the
 * augmented matrix.  Returns 0 (and logs) on failure. */
static int zoh_matrices(Instance *inst, double h, double *Phi, double *Gamma)
{
    ExpmWork *w = &inst->work;
    const PlantData *d = &inst->d;
    memset(w->M, 0, sizeof w->M);
    for (int i = 0; i < NX; ++i) {
        for (int j = 0; j < NX; ++j) w->M[i * NAUG + j] = d->A[i * NX + j] * h;
        for (int j = 0; j < NU; ++j) w->M[i * NAUG + NX + j] = d->B[i * NU + j] * h;
    }
    if (!expm_pade13(w, w->M, w->E, NAUG)) {
        LOG_ERROR(inst, "the step matrices e^{A h} for h = %.16g s overflowed or could not be "
                  "computed; use a smaller communication step", h);
        return 0;
    }
    for (int i = 0; i < NX; ++i) {
        for (int j = 0; j < NX; ++j) Phi[i * NX + j] = w->E[i * NAUG + j];
        for (int j = 0; j < NU; ++j) Gamma[i * NU + j] = w->E[i * NAUG + NX + j];
    }
    return 1;
}

/* x <- Phi x + Gamma u_eff */
static void zoh_apply(PlantData *d, const double *Phi, const double *Gamma, int damaged)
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
static int zoh_substep(Instance *inst, double h, int damaged, int use_cache)
{
    ZohCache *z = &inst->zoh;
    PlantData *d = &inst->d;
    if (use_cache) {
        if (!(z->valid && z->h == h && memcmp(z->A, d->A, sizeof z->A) == 0 &&
              memcmp(z->B, d->B, sizeof z->B) == 0)) {
            z->valid = 0;
            if (!zoh_matrices(inst, h, z->Phi, z->Gamma)) return 0;
            z->h = h;
            memcpy(z->A, d->A, sizeof z->A);
            memcpy(z->B, d->B, sizeof z->B);
            z->valid = 1;
            log_message(inst, fmi2OK, "logAll", "computed the step matrices for h = %.16g s", h);
        }
        zoh_apply(d, z->Phi, z->Gamma, damaged);
    } else {
        double Phi[NX * NX], Gamma[NX * NU];
        if (!zoh_matrices(inst, h, Phi, Gamma)) return 0;
        zoh_apply(d, Phi, Gamma, damaged);
    }
    return 1;
}

/* ------------------------------------------------------------------------ */
/* Values                                                                   */
/* ------------------------------------------------------------------------ */

static void set_defaults(PlantData *d)
{
    memset(d, 0, sizeof *d);
    d->mode = MODE_INSTANTIATED;
    memcpy(d->A, plant_A, sizeof d->A);
    memcpy(d->B, plant_B, sizeof d->B);
    memcpy(d->u, plant_u_start, sizeof d->u); /* the start values of modelDescription.xml */
    d->fault_surface = plant_fault_surface_start;
    d->fault_degree = plant_fault_degree_start;
    d->fault_onset_time = plant_fault_onset_start;
    /* x0 = 0, time 0 */
}

/* Structured name of a Real variable, for messages. */
static void real_name(fmi2ValueReference vr, char *buf, size_t size)
{
    if (vr < PLANT_VR_Y) snprintf(buf, size, "u[%u]", vr - PLANT_VR_U + 1);
    else if (vr < PLANT_VR_X) snprintf(buf, size, "y[%u]", vr - PLANT_VR_Y + 1);
    else if (vr < PLANT_VR_DERX) snprintf(buf, size, "x[%u]", vr - PLANT_VR_X + 1);
    else if (vr < PLANT_VR_X0) snprintf(buf, size, "der(x[%u])", vr - PLANT_VR_DERX + 1);
    else if (vr < PLANT_VR_FAULT_DEGREE) snprintf(buf, size, "x0[%u]", vr - PLANT_VR_X0 + 1);
    else if (vr == PLANT_VR_FAULT_DEGREE) snprintf(buf, size, "fault_degree");
    else if (vr == PLANT_VR_FAULT_ONSET_TIME) snprintf(buf, size, "fault_onset_time");
    else if (vr < PLANT_VR_B) {
        unsigned k = vr - PLANT_VR_A;
        snprintf(buf, size, "A[%u,%u]", k / NX + 1, k % NX + 1);
    } else if (vr < PLANT_VR_SENSOR_BIAS) {
        unsigned k = vr - PLANT_VR_B;
        snprintf(buf, size, "B[%u,%u]", k / NU + 1, k % NU + 1);
    } else if (vr < PLANT_VR_FAULT2_DEGREE)
        snprintf(buf, size, "sensor_bias[%u]", vr - PLANT_VR_SENSOR_BIAS + 1);
    else if (vr == PLANT_VR_FAULT2_DEGREE) snprintf(buf, size, "fault2_degree");
    else if (vr == PLANT_VR_FAULT2_ONSET_TIME) snprintf(buf, size, "fault2_onset_time");
    else snprintf(buf, size, "(none)");
}

static fmi2Status get_real(Instance *inst, fmi2ValueReference vr, fmi2Real *value)
{
    const PlantData *d = &inst->d;
    if (vr < PLANT_VR_Y) *value = d->u[vr - PLANT_VR_U];
    else if (vr < PLANT_VR_X) {
        double y[NY];
        measured_outputs(d, y);
        *value = y[vr - PLANT_VR_Y];
    } else if (vr < PLANT_VR_DERX) *value = d->x[vr - PLANT_VR_X];
    else if (vr < PLANT_VR_X0) {
        double dx[NX];
        compute_derivatives(d, dx);
        *value = dx[vr - PLANT_VR_DERX];
    } else if (vr < PLANT_VR_FAULT_DEGREE) *value = d->x0[vr - PLANT_VR_X0];
    else if (vr == PLANT_VR_FAULT_DEGREE) *value = d->fault_degree;
    else if (vr == PLANT_VR_FAULT_ONSET_TIME) *value = d->fault_onset_time;
    else if (vr < PLANT_VR_B) *value = d->A[vr - PLANT_VR_A];
    else if (vr < PLANT_VR_SENSOR_BIAS) *value = d->B[vr - PLANT_VR_B];
    else if (vr < PLANT_VR_FAULT2_DEGREE) *value = d->sensor_bias[vr - PLANT_VR_SENSOR_BIAS];
    else if (vr == PLANT_VR_FAULT2_DEGREE) *value = d->fault2_degree;
    else if (vr == PLANT_VR_FAULT2_ONSET_TIME) *value = d->fault2_onset_time;
    else {
        LOG_ERROR(inst, "fmi2GetReal: there is no Real variable with value reference %u "
                  "(Real value references are 0..%u)", vr, PLANT_VR_REAL_END - 1);
        return fmi2Error;
    }
    return fmi2OK;
}

/* Check one Real value against its variable: value reference, causality and
 * variability versus the current mode, finiteness, range. */
static fmi2Status check_real(Instance *inst, fmi2ValueReference vr, fmi2Real value)
{
    char name[64];
    int mode = inst->d.mode;
    int is_input = vr < PLANT_VR_Y;
    int is_fixed = (vr >= PLANT_VR_X0 && vr < PLANT_VR_FAULT_DEGREE) ||
                   (vr >= PLANT_VR_A && vr < PLANT_VR_FAULT2_DEGREE);
    int is_tunable = vr == PLANT_VR_FAULT_DEGREE || vr == PLANT_VR_FAULT_ONSET_TIME ||
                     vr == PLANT_VR_FAULT2_DEGREE || vr == PLANT_VR_FAULT2_ONSET_TIME;

    if (vr >= PLANT_VR_REAL_END) {
        LOG_ERROR(inst, "fmi2SetReal: there is no Real variable with value reference %u "
                  "(Real value references are 0..%u)", vr, PLANT_VR_REAL_END - 1);
        return fmi2Error;
    }
    real_name(vr, name, sizeof name);
    if (!is_input && !is_fixed && !is_tunable) {
        LOG_ERROR(inst, "fmi2SetReal: %s (value reference %u) is computed by the plant and "
                  "cannot be set", name, vr);
        return fmi2Error;
    }
    if (is_fixed && !(mode & MODES_BEFORE_INIT_DONE)) {
        LOG_ERROR(inst, "fmi2SetReal: %s is a fixed parameter and can only be set before "
                  "fmi2ExitInitializationMode (the instance is in %s)", name, mode_name(mode));
        return fmi2Error;
    }
    if (is_tunable && !(mode & (MODES_BEFORE_INIT_DONE | MODE_EVENT | MODE_STEP_COMPLETE))) {
        LOG_ERROR(inst, "fmi2SetReal: %s is a tunable parameter and cannot be set in %s "
                  "(model exchange: only in event mode)", name, mode_name(mode));
        return fmi2Error;
    }
    if (is_input && !(mode & (MODES_BEFORE_INIT_DONE | MODE_EVENT | MODE_CONTINUOUS |
                              MODE_STEP_COMPLETE))) {
        LOG_ERROR(inst, "fmi2SetReal: the input %s cannot be set in %s", name, mode_name(mode));
        return fmi2Error;
    }
    if (!isfinite(value)) {
        LOG_ERROR(inst, "fmi2SetReal: %s = %g is not a finite number; the value is rejected",
                  name, value);
        return fmi2Error;
    }
    if (is_input && !(value >= plant_u_min[vr - PLANT_VR_U] &&
                      value <= plant_u_max[vr - PLANT_VR_U])) {
        unsigned k = vr - PLANT_VR_U;
        LOG_ERROR(inst, "fmi2SetReal: input %s (%s) = %.16g is outside its plausible range "
                  "[%.16g, %.16g] (min/max in modelDescription.xml); the value is rejected",
                  name, plant_input_names[k], value, plant_u_min[k], plant_u_max[k]);
        return fmi2Error;
    }
    if (vr >= PLANT_VR_X0 && vr < PLANT_VR_FAULT_DEGREE && fabs(value) > PLANT_STATE_BOUND) {
        LOG_ERROR(inst, "fmi2SetReal: %s (initial value of %s) = %.16g exceeds the state bound "
                  "%g of a non-diverging state; the value is rejected", name,
                  plant_state_names[vr - PLANT_VR_X0], value, PLANT_STATE_BOUND);
        return fmi2Error;
    }
    if ((vr == PLANT_VR_FAULT_DEGREE || vr == PLANT_VR_FAULT2_DEGREE) &&
        !(value >= 0.0 && value <= 1.0)) {
        LOG_ERROR(inst, "fmi2SetReal: %s = %.16g is outside [0, 1] (the fraction of "
                  "the surface lost: 0 = intact, 1 = surface gone); the value is rejected, "
                  "not clipped", name, value);
        return fmi2Error;
    }
    return fmi2OK;
}

static void set_real(PlantData *d, fmi2ValueReference vr, fmi2Real value)
{
    if (vr < PLANT_VR_Y) d->u[vr - PLANT_VR_U] = value;
    else if (vr >= PLANT_VR_X0 && vr < PLANT_VR_FAULT_DEGREE) {
        unsigned k = vr - PLANT_VR_X0;
        d->x0[k] = value;
        d->x[k] = value; /* before initialization ends, the state is its initial value */
    } else if (vr == PLANT_VR_FAULT_DEGREE) d->fault_degree = value;
    else if (vr == PLANT_VR_FAULT_ONSET_TIME) d->fault_onset_time = value;
    else if (vr >= PLANT_VR_A && vr < PLANT_VR_B) d->A[vr - PLANT_VR_A] = value;
    else if (vr >= PLANT_VR_B && vr < PLANT_VR_SENSOR_BIAS) d->B[vr - PLANT_VR_B] = value;
    else if (vr >= PLANT_VR_SENSOR_BIAS && vr < PLANT_VR_FAULT2_DEGREE)
        d->sensor_bias[vr - PLANT_VR_SENSOR_BIAS] = value;
    else if (vr == PLANT_VR_FAULT2_DEGREE) d->fault2_degree = value;
    else if (vr == PLANT_VR_FAULT2_ONSET_TIME) d->fault2_onset_time = value;
}

/* ------------------------------------------------------------------------ */
/* Common functions                                                         */
/* ------------------------------------------------------------------------ */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    Instance *inst = check_call(c, "fmi2SetDebugLogging", MODES_ANY);
    if (!inst) return fmi2Error;
    if (nCategories > 0 && categories == NULL) {
        LOG_ERROR(inst, "fmi2SetDebugLogging: nCategories = %u but categories is NULL",
                  (unsigned)nCategories);
        return fmi2Error;
    }
    for (size_t k = 0; k < nCategories; ++k) {
        const char *cat = categories[k];
        if (cat == NULL || (strcmp(cat, "logEvents") && strcmp(cat, "logAll") &&
                            strcmp(cat, "logStatusError") && strcmp(cat, "logStatusWarning"))) {
            LOG_ERROR(inst, "fmi2SetDebugLogging: unknown log category '%s' (known: logEvents, "
                      "logStatusWarning, logStatusError, logAll)", cat ? cat : "(null)");
            return fmi2Error;
        }
    }
    inst->logging_on = loggingOn ? 1 : 0;
    if (nCategories == 0) {
        inst->log_events = inst->log_all = 1;
    } else {
        inst->log_events = inst->log_all = 0;
        for (size_t k = 0; k < nCategories; ++k) {
            if (!strcmp(categories[k], "logEvents")) inst->log_events = 1;
            if (!strcmp(categories[k], "logAll")) inst->log_events = inst->log_all = 1;
        }
    }
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    Instance *inst;
    (void)fmuResourceLocation; /* the plant needs no resources */
    (void)visible;
    if (functions == NULL) return NULL; /* nowhere to report to */
    if (functions->allocateMemory != NULL)
        inst = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    else
        inst = (Instance *)calloc(1, sizeof(Instance));
    if (inst == NULL) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error,
                              "logStatusError", "fmi2Instantiate: out of memory");
        return NULL;
    }
    memset(inst, 0, sizeof *inst);
    inst->callbacks = *functions;
    snprintf(inst->instance_name, sizeof inst->instance_name, "%s",
             instanceName ? instanceName : "");
    inst->logging_on = loggingOn ? 1 : 0;
    inst->log_events = inst->log_all = 1;
    inst->type = fmuType;

    if (instanceName == NULL || instanceName[0] == '\0') {
        LOG_ERROR(inst, "fmi2Instantiate: the instance name must not be empty");
        goto fail;
    }
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        LOG_ERROR(inst, "fmi2Instantiate: unknown FMU type %d", (int)fmuType);
        goto fail;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, PLANT_GUID) != 0) {
        LOG_ERROR(inst, "fmi2Instantiate: GUID '%s' does not match this binary's '%s' (the "
                  "modelDescription.xml and the shared library are from different builds)",
                  fmuGUID ? fmuGUID : "(null)", PLANT_GUID);
        goto fail;
    }
    set_defaults(&inst->d);
    return inst;

fail:
    if (functions->freeMemory) functions->freeMemory(inst);
    else free(inst);
    return NULL;
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (inst == NULL) return;
    if (inst->callbacks.freeMemory) inst->callbacks.freeMemory(inst);
    else free(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined,
                               fmi2Real stopTime)
{
    Instance *inst = check_call(c, "fmi2SetupExperiment", MODE_INSTANTIATED);
    (void)toleranceDefined; (void)tolerance; /* exact (CS) or solver-driven (ME) */
    if (!inst) return fmi2Error;
    if (!isfinite(startTime)) {
        LOG_ERROR(inst, "fmi2SetupExperiment: startTime = %g is not finite", startTime);
        return fmi2Error;
    }
    if (stopTimeDefined && !(stopTime >= startTime)) {
        LOG_ERROR(inst, "fmi2SetupExperiment: stopTime = %.16g is before startTime = %.16g",
                  stopTime, startTime);
        return fmi2Error;
    }
    inst->d.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    Instance *inst = check_call(c, "fmi2EnterInitializationMode", MODE_INSTANTIATED);
    if (!inst) return fmi2Error;
    inst->d.mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *inst = check_call(c, "fmi2ExitInitializationMode", MODE_INITIALIZATION);
    if (!inst) return fmi2Error;
    memcpy(inst->d.x, inst->d.x0, sizeof inst->d.x);
    inst->d.mode = inst->type == fmi2ModelExchange ? MODE_EVENT : MODE_STEP_COMPLETE;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    Instance *inst = check_call(c, "fmi2Terminate",
                                MODE_EVENT | MODE_CONTINUOUS | MODE_STEP_COMPLETE);
    if (!inst) return fmi2Error;
    inst->d.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *inst = check_call(c, "fmi2Reset", MODES_ANY);
    if (!inst) return fmi2Error;
    set_defaults(&inst->d);
    inst->zoh.valid = 0;
    return fmi2OK;
}

/* Getting values is harmless in every mode: outputs and derivatives are
 * functions of the current data (before initialization: of x0 and u). */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       fmi2Real value[])
{
    Instance *inst = check_call(c, "fmi2GetReal", MODES_ANY);
    if (!inst) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) {
        LOG_ERROR(inst, "fmi2GetReal: vr or value is NULL");
        return fmi2Error;
    }
    for (size_t k = 0; k < nvr; ++k)
        if (get_real(inst, vr[k], &value[k]) != fmi2OK) return fmi2Error;
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    Instance *inst = check_call(c, "fmi2GetInteger", MODES_ANY);
    if (!inst) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) {
        LOG_ERROR(inst, "fmi2GetInteger: vr or value is NULL");
        return fmi2Error;
    }
    for (size_t k = 0; k < nvr; ++k) {
        int *slot = integer_slot(&inst->d, vr[k]);
        if (slot == NULL) {
            LOG_ERROR(inst, "fmi2GetInteger: there is no Integer variable with value reference "
                      "%u (Integer value references are %u..%u)", vr[k], PLANT_VR_FAULT_SURFACE,
                      PLANT_VR_INTEGER_END - 1);
            return fmi2Error;
        }
        value[k] = *slot;
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    Instance *inst = check_call(c, "fmi2GetBoolean", MODES_ANY);
    (void)value;
    if (!inst) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR(inst, "fmi2GetBoolean: the plant has no Boolean variables (value reference %u)",
              vr ? vr[0] : 0u);
    return fmi2Error;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    Instance *inst = check_call(c, "fmi2GetString", MODES_ANY);
    (void)value;
    if (!inst) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR(inst, "fmi2GetString: the plant has no String variables (value reference %u)",
              vr ? vr[0] : 0u);
    return fmi2Error;
}

/* All values are checked before any is stored, so a rejected call changes
 * nothing. */
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    Instance *inst = check_call(c, "fmi2SetReal", MODES_ANY & ~MODE_TERMINATED);
    if (!inst) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) {
        LOG_ERROR(inst, "fmi2SetReal: vr or value is NULL");
        return fmi2Error;
    }
    for (size_t k = 0; k < nvr; ++k)
        if (check_real(inst, vr[k], value[k]) != fmi2OK) return fmi2Error;
    for (size_t k = 0; k < nvr; ++k) set_real(&inst->d, vr[k], value[k]);
    return fmi2OK;
}

/* The Integer variable of a value reference, or NULL. */
static int *integer_slot(PlantData *d, fmi2ValueReference vr)
{
    if (vr == PLANT_VR_FAULT_SURFACE) return &d->fault_surface;
    if (vr == PLANT_VR_FAULT2_SURFACE) return &d->fault2_surface;
    if (vr >= PLANT_VR_DELAY_STEPS && vr < PLANT_VR_INTEGER_END)
        return &d->delay_steps[vr - PLANT_VR_DELAY_STEPS];
    return NULL;
}

static fmi2Status check_integer(Instance *inst, fmi2ValueReference vr, fmi2Integer value)
{
    int mode = inst->d.mode;
    if (integer_slot(&inst->d, vr) == NULL) {
        LOG_ERROR(inst, "fmi2SetInteger: there is no Integer variable with value reference %u "
                  "(Integer value references are %u..%u)", vr, PLANT_VR_FAULT_SURFACE,
                  PLANT_VR_INTEGER_END - 1);
        return fmi2Error;
    }
    if (vr >= PLANT_VR_DELAY_STEPS) {
        unsigned j = vr - PLANT_VR_DELAY_STEPS;
        if (!(mode & MODES_BEFORE_INIT_DONE)) {
            LOG_ERROR(inst, "fmi2SetInteger: measurement_delay_steps[%u] is a fixed parameter "
                      "and can only be set before fmi2ExitInitializationMode (the instance is "
                      "in %s)", j + 1, mode_name(mode));
            return fmi2Error;
        }
        if (value < 0 || value > PLANT_MAX_DELAY_STEPS) {
            LOG_ERROR(inst, "fmi2SetInteger: measurement_delay_steps[%u] = %d is out of range "
                      "0..%d (communication steps); the value is rejected", j + 1, (int)value,
                      PLANT_MAX_DELAY_STEPS);
            return fmi2Error;
        }
        if (value != 0 && inst->type == fmi2ModelExchange) {
            LOG_ERROR(inst, "fmi2SetInteger: measurement_delay_steps[%u] = %d: a delay in "
                      "communication steps needs co-simulation; model exchange has no "
                      "communication step", j + 1, (int)value);
            return fmi2Error;
        }
        return fmi2OK;
    }
    {
        const char *name = vr == PLANT_VR_FAULT_SURFACE ? "fault_surface" : "fault2_surface";
        if (!(mode & (MODES_BEFORE_INIT_DONE | MODE_EVENT | MODE_STEP_COMPLETE))) {
            LOG_ERROR(inst, "fmi2SetInteger: %s is a tunable parameter and cannot be "
                      "set in %s (model exchange: only in event mode)", name, mode_name(mode));
            return fmi2Error;
        }
        if (value < 0 || value > NU) {
            LOG_ERROR(inst, "fmi2SetInteger: %s = %d is out of range: 0 (no fault) "
                      "or 1..%d (the index of the damaged input u[i]); the value is rejected",
                      name, (int)value, NU);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    Instance *inst = check_call(c, "fmi2SetInteger", MODES_ANY & ~MODE_TERMINATED);
    if (!inst) return fmi2Error;
    if (nvr > 0 && (vr == NULL || value == NULL)) {
        LOG_ERROR(inst, "fmi2SetInteger: vr or value is NULL");
        return fmi2Error;
    }
    {
        /* checked on a copy, stored only when every value is valid */
        PlantData next = inst->d;
        for (size_t k = 0; k < nvr; ++k) {
            if (check_integer(inst, vr[k], value[k]) != fmi2OK) return fmi2Error;
            *integer_slot(&next, vr[k]) = value[k];
        }
        if (next.fault_surface > 0 && next.fault_surface == next.fault2_surface) {
            LOG_ERROR(inst, "fmi2SetInteger: fault_surface = fault2_surface = %d: a double fault "
                      "needs two different surfaces; the values are rejected", next.fault_surface);
            return fmi2Error;
        }
        inst->d = next;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    Instance *inst = check_call(c, "fmi2SetBoolean", MODES_ANY);
    (void)value;
    if (!inst) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR(inst, "fmi2SetBoolean: the plant has no Boolean variables (value reference %u)",
              vr ? vr[0] : 0u);
    return fmi2Error;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    Instance *inst = check_call(c, "fmi2SetString", MODES_ANY);
    (void)value;
    if (!inst) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    LOG_ERROR(inst, "fmi2SetString: the plant has no String variables (value reference %u)",
              vr ? vr[0] : 0u);
    return fmi2Error;
}

/* ------------------------------------------------------------------------ */
/* FMU state                                                                */
/* ------------------------------------------------------------------------ */

static void *allocate(Instance *inst, size_t size)
{
    void *p = inst->callbacks.allocateMemory ? inst->callbacks.allocateMemory(1, size)
                                             : calloc(1, size);
    if (p == NULL) LOG_ERROR(inst, "out of memory (%u bytes)", (unsigned)size);
    return p;
}

static void release(Instance *inst, void *p)
{
    if (p == NULL) return;
    if (inst->callbacks.freeMemory) inst->callbacks.freeMemory(p);
    else free(p);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    Instance *inst = check_call(c, "fmi2GetFMUstate", MODES_ANY);
    if (!inst) return fmi2Error;
    if (FMUstate == NULL) {
        LOG_ERROR(inst, "fmi2GetFMUstate: FMUstate is NULL");
        return fmi2Error;
    }
    if (*FMUstate == NULL) {
        *FMUstate = allocate(inst, sizeof(PlantData));
        if (*FMUstate == NULL) return fmi2Error;
    }
    memcpy(*FMUstate, &inst->d, sizeof(PlantData));
    return fmi2OK;
}

/* The cache holds its own copy of A and B, so restoring a state needs no
 * invalidation: the next step recomputes only if h, A or B differ, and the
 * recomputation is deterministic, so a rollback continues bit-identically. */
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    Instance *inst = check_call(c, "fmi2SetFMUstate", MODES_ANY);
    if (!inst) return fmi2Error;
    if (FMUstate == NULL) {
        LOG_ERROR(inst, "fmi2SetFMUstate: FMUstate is NULL");
        return fmi2Error;
    }
    memcpy(&inst->d, FMUstate, sizeof(PlantData));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    Instance *inst = check_call(c, "fmi2FreeFMUstate", MODES_ANY);
    if (!inst) return fmi2Error;
    if (FMUstate == NULL) return fmi2OK;
    release(inst, *FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    Instance *inst = check_call(c, "fmi2SerializedFMUstateSize", MODES_ANY);
    (void)FMUstate;
    if (!inst) return fmi2Error;
    if (size == NULL) {
        LOG_ERROR(inst, "fmi2SerializedFMUstateSize: size is NULL");
        return fmi2Error;
    }
    *size = sizeof(StateHeader) + sizeof(PlantData);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[],
                                 size_t size)
{
    StateHeader header;
    Instance *inst = check_call(c, "fmi2SerializeFMUstate", MODES_ANY);
    if (!inst) return fmi2Error;
    if (FMUstate == NULL || serializedState == NULL) {
        LOG_ERROR(inst, "fmi2SerializeFMUstate: FMUstate or serializedState is NULL");
        return fmi2Error;
    }
    if (size < sizeof header + sizeof(PlantData)) {
        LOG_ERROR(inst, "fmi2SerializeFMUstate: buffer of %u bytes is too small (need %u)",
                  (unsigned)size, (unsigned)(sizeof header + sizeof(PlantData)));
        return fmi2Error;
    }
    memset(&header, 0, sizeof header);
    header.magic = STATE_MAGIC;
    header.version = STATE_VERSION;
    header.data_size = (unsigned)sizeof(PlantData);
    snprintf(header.guid, sizeof header.guid, "%s", PLANT_GUID);
    memcpy(serializedState, &header, sizeof header);
    memcpy(serializedState + sizeof header, FMUstate, sizeof(PlantData));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    StateHeader header;
    PlantData data;
    Instance *inst = check_call(c, "fmi2DeSerializeFMUstate", MODES_ANY);
    if (!inst) return fmi2Error;
    if (serializedState == NULL || FMUstate == NULL) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: serializedState or FMUstate is NULL");
        return fmi2Error;
    }
    if (size != sizeof header + sizeof(PlantData)) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: %u bytes given, a state of this FMU has %u",
                  (unsigned)size, (unsigned)(sizeof header + sizeof(PlantData)));
        return fmi2Error;
    }
    memcpy(&header, serializedState, sizeof header);
    memcpy(&data, serializedState + sizeof header, sizeof data);
    header.guid[sizeof header.guid - 1] = '\0';
    if (header.magic != STATE_MAGIC || header.version != STATE_VERSION ||
        header.data_size != sizeof(PlantData) || strcmp(header.guid, PLANT_GUID) != 0) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: the bytes are not a state of this FMU "
                  "(GUID '%s', expected '%s')", header.guid, PLANT_GUID);
        return fmi2Error;
    }
    int corrupt = !(data.mode & MODES_ANY) || data.fault_surface < 0 || data.fault_surface > NU ||
                  !(data.fault_degree >= 0.0 && data.fault_degree <= 1.0) ||
                  !isfinite(data.time) || !isfinite(data.fault_onset_time) ||
                  data.fault2_surface < 0 || data.fault2_surface > NU ||
                  (data.fault2_surface > 0 && data.fault2_surface == data.fault_surface) ||
                  !(data.fault2_degree >= 0.0 && data.fault2_degree <= 1.0) ||
                  !isfinite(data.fault2_onset_time) || data.steps_done < 0 ||
                  diverging_state(data.x) >= 0 || diverging_state(data.x0) >= 0;
    for (int j = 0; j < NY; ++j)
        if (!isfinite(data.sensor_bias[j]) || data.delay_steps[j] < 0 ||
            data.delay_steps[j] > PLANT_MAX_DELAY_STEPS) corrupt = 1;
    for (int k = 0; k < RING * NY; ++k)
        if (!isfinite(data.y_hist[k])) corrupt = 1;
    for (int k = 0; k < NU; ++k)
        if (!(data.u[k] >= plant_u_min[k] && data.u[k] <= plant_u_max[k])) corrupt = 1;
    for (int k = 0; k < NX * NX; ++k)
        if (!isfinite(data.A[k])) corrupt = 1;
    for (int k = 0; k < NX * NU; ++k)
        if (!isfinite(data.B[k])) corrupt = 1;
    if (corrupt) {
        LOG_ERROR(inst, "fmi2DeSerializeFMUstate: the serialized state is corrupt");
        return fmi2Error;
    }
    if (*FMUstate == NULL) {
        *FMUstate = allocate(inst, sizeof(PlantData));
        if (*FMUstate == NULL) return fmi2Error;
    }
    memcpy(*FMUstate, &data, sizeof data);
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[])
{
    Instance *inst = (Instance *)c;
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown;
    (void)dvUnknown;
    if (!inst) return fmi2Error;
    LOG_ERROR(inst, "fmi2GetDirectionalDerivative is not supported "
              "(providesDirectionalDerivative=\"false\"); the Jacobians are the parameters "
              "A, B and the constants C, D");
    return fmi2Error;
}

/* ------------------------------------------------------------------------ */
/* Model exchange                                                           */
/* ------------------------------------------------------------------------ */

fmi2Status fmi2EnterEventMode(fmi2Component c)
{
    Instance *inst = check_type(check_call(c, "fmi2EnterEventMode", MODE_EVENT | MODE_CONTINUOUS),
                                "fmi2EnterEventMode", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    inst->d.mode = MODE_EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo)
{
    Instance *inst = check_type(check_call(c, "fmi2NewDiscreteStates", MODE_EVENT),
                                "fmi2NewDiscreteStates", fmi2ModelExchange);
    PlantData *d;
    if (!inst) return fmi2Error;
    if (eventInfo == NULL) {
        LOG_ERROR(inst, "fmi2NewDiscreteStates: eventInfo is NULL");
        return fmi2Error;
    }
    d = &inst->d;
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False; /* x is continuous at the onset */
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    /* An onset makes der(x) jump: announce the next one while it lies ahead. */
    for (int f = 0; f < 2; ++f) {
        if (fault_defined(d, f) && !fault_active(d, f, d->time) &&
            (!eventInfo->nextEventTimeDefined || onset_of(d, f) < eventInfo->nextEventTime)) {
            eventInfo->nextEventTimeDefined = fmi2True;
            eventInfo->nextEventTime = onset_of(d, f);
        }
        if (fault_active(d, f, d->time))
            log_message(inst, fmi2OK, "logEvents", "t = %.16g s: damage of degree %g acts on "
                        "input u[%d] (onset %.16g s)", d->time, degree_of(d, f), surface_of(d, f),
                        onset_of(d, f));
    }
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c)
{
    Instance *inst = check_type(check_call(c, "fmi2EnterContinuousTimeMode", MODE_EVENT),
                                "fmi2EnterContinuousTimeMode", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    inst->d.mode = MODE_CONTINUOUS;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation)
{
    Instance *inst = check_type(check_call(c, "fmi2CompletedIntegratorStep", MODE_CONTINUOUS),
                                "fmi2CompletedIntegratorStep", fmi2ModelExchange);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!inst) return fmi2Error;
    if (enterEventMode) *enterEventMode = fmi2False;
    if (terminateSimulation) *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time)
{
    Instance *inst = check_type(check_call(c, "fmi2SetTime", MODE_EVENT | MODE_CONTINUOUS),
                                "fmi2SetTime", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    if (!isfinite(time)) {
        LOG_ERROR(inst, "fmi2SetTime: time = %g is not finite", time);
        return fmi2Error;
    }
    inst->d.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx)
{
    Instance *inst = check_type(check_call(c, "fmi2SetContinuousStates", MODE_CONTINUOUS),
                                "fmi2SetContinuousStates", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    if (nx != NX || x == NULL) {
        LOG_ERROR(inst, "fmi2SetContinuousStates: nx = %u, the plant has %d states",
                  (unsigned)nx, NX);
        return fmi2Error;
    }
    for (size_t k = 0; k < nx; ++k) {
        if (!isfinite(x[k])) {
            LOG_ERROR(inst, "fmi2SetContinuousStates: x[%u] = %g is not finite",
                      (unsigned)k + 1, x[k]);
            return fmi2Error;
        }
    }
    {
        int bad = diverging_state(x);
        if (bad >= 0) {
            LOG_ERROR(inst, "fmi2SetContinuousStates: the plant diverges: at t = %.16g s the "
                      "state x[%d] (%s) = %.16g is beyond the bound %g; the state is rejected",
                      inst->d.time, bad + 1, plant_state_names[bad], x[bad], PLANT_STATE_BOUND);
            return fmi2Error;
        }
    }
    memcpy(inst->d.x, x, sizeof inst->d.x);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx)
{
    Instance *inst = check_type(check_call(c, "fmi2GetDerivatives",
                                           MODE_INITIALIZATION | MODE_EVENT | MODE_CONTINUOUS |
                                           MODE_TERMINATED),
                                "fmi2GetDerivatives", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    if (nx != NX || derivatives == NULL) {
        LOG_ERROR(inst, "fmi2GetDerivatives: nx = %u, the plant has %d states", (unsigned)nx, NX);
        return fmi2Error;
    }
    compute_derivatives(&inst->d, derivatives);
    for (int i = 0; i < NX; ++i) {
        if (!isfinite(derivatives[i])) {
            int bad = diverging_state(inst->d.x);
            int k = bad >= 0 ? bad : i;
            LOG_ERROR(inst, "fmi2GetDerivatives: the plant diverges: at t = %.16g s der(x[%d]) "
                      "(of %s) = %g is not finite; the state x[%d] (%s) = %.16g", inst->d.time,
                      i + 1, plant_state_names[i], derivatives[i], k + 1, plant_state_names[k],
                      inst->d.x[k]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni)
{
    Instance *inst = check_type(check_call(c, "fmi2GetEventIndicators", MODES_ANY),
                                "fmi2GetEventIndicators", fmi2ModelExchange);
    (void)eventIndicators;
    if (!inst) return fmi2Error;
    if (ni != 0) {
        LOG_ERROR(inst, "fmi2GetEventIndicators: ni = %u, the plant has no event indicators "
                  "(its only event is the fault onset, a time event)", (unsigned)ni);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{
    Instance *inst = check_type(check_call(c, "fmi2GetContinuousStates", MODES_ANY),
                                "fmi2GetContinuousStates", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    if (nx != NX || x == NULL) {
        LOG_ERROR(inst, "fmi2GetContinuousStates: nx = %u, the plant has %d states",
                  (unsigned)nx, NX);
        return fmi2Error;
    }
    memcpy(x, inst->d.x, sizeof inst->d.x);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx)
{
    Instance *inst = check_type(check_call(c, "fmi2GetNominalsOfContinuousStates", MODES_ANY),
                                "fmi2GetNominalsOfContinuousStates", fmi2ModelExchange);
    if (!inst) return fmi2Error;
    if (nx != NX || x_nominal == NULL) {
        LOG_ERROR(inst, "fmi2GetNominalsOfContinuousStates: nx = %u, the plant has %d states",
                  (unsigned)nx, NX);
        return fmi2Error;
    }
    for (size_t k = 0; k < nx; ++k) x_nominal[k] = 1.0;
    return fmi2OK;
}

/* ------------------------------------------------------------------------ */
/* Co-simulation                                                            */
/* ------------------------------------------------------------------------ */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    Instance *inst = (Instance *)c;
    (void)vr; (void)nvr; (void)order; (void)value;
    if (!inst) return fmi2Error;
    LOG_ERROR(inst, "fmi2SetRealInputDerivatives is not supported (canInterpolateInputs="
              "\"false\"): the plant holds its inputs constant over a step");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    Instance *inst = (Instance *)c;
    (void)vr; (void)nvr; (void)order; (void)value;
    if (!inst) return fmi2Error;
    LOG_ERROR(inst, "fmi2GetRealOutputDerivatives is not supported (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

/* x from t to t_end exactly: one cached step, or sub-steps split at the fault onsets
 * strictly inside the step (not cached: one-off lengths).  Returns 0 on failure. */
static int integrate_step(Instance *inst, double t, double t_end, double h)
{
    PlantData *d = &inst->d;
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
    if (nc == 0) return zoh_substep(inst, h, active_faults(d, t), 1);
    cuts[nc] = t_end;
    {
        double from = t;
        for (int k = 0; k <= nc; ++k) {
            if (cuts[k] <= from) continue; /* two onsets at the same time */
            log_message(inst, fmi2OK, "logEvents", "t = %.16g s: fault onset inside the step, split: sub-step of %.16g s up to "
                        "%.16g s (fault onset inside the step)", from, cuts[k] - from, cuts[k]);
            if (!zoh_substep(inst, cuts[k] - from, active_faults(d, from), 0)) return 0;
            from = cuts[k];
        }
    }
    return 1;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    Instance *inst = check_type(check_call(c, "fmi2DoStep", MODE_STEP_COMPLETE), "fmi2DoStep",
                                fmi2CoSimulation);
    PlantData *d;
    double t, h, t_end, x_saved[NX];
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!inst) return fmi2Error;
    d = &inst->d;
    t = currentCommunicationPoint;
    h = communicationStepSize;
    if (!(h > 0.0) || !isfinite(h)) {
        LOG_ERROR(inst, "fmi2DoStep: communicationStepSize = %g must be a positive finite "
                  "number", h);
        return fmi2Error;
    }
    if (!isfinite(t) || fabs(t - d->time) > 1e3 * time_tolerance(t, d->time)) {
        LOG_ERROR(inst, "fmi2DoStep: currentCommunicationPoint = %.16g s but the plant is at "
                  "t = %.16g s (steps must follow each other; roll back with fmi2SetFMUstate)",
                  t, d->time);
        return fmi2Error;
    }
    t_end = t + h;
    memcpy(x_saved, d->x, sizeof x_saved);
    {
        /* the output of this communication point, for the delayed measurements; the
         * slot it takes held an output older than the longest delay */
        double y_now[NY];
        compute_outputs(d, y_now);
        memcpy(&d->y_hist[(d->steps_done % RING) * NY], y_now, sizeof y_now);
    }
    if (!integrate_step(inst, t, t_end, h)) {
        memcpy(d->x, x_saved, sizeof x_saved);
        return fmi2Error;
    }
    {
        int bad = diverging_state(d->x);
        if (bad >= 0) {
            double value = d->x[bad];
            memcpy(d->x, x_saved, sizeof x_saved);
            LOG_ERROR(inst, "fmi2DoStep: the plant diverges: over the step from t = %.16g s to "
                      "t = %.16g s the state x[%d] (%s) would become %.16g (not finite or "
                      "beyond the bound %g); the step is rejected and the state stays at "
                      "t = %.16g s (an unstable plant, e.g. a perturbed A, or an input too "
                      "large)", t, t_end, bad + 1, plant_state_names[bad], value,
                      PLANT_STATE_BOUND, t);
            return fmi2Error;
        }
    }
    {
        /* A bounded state can still give a non-finite output through a huge C or D. */
        double y[NY];
        compute_outputs(d, y);
        for (int i = 0; i < NY; ++i) {
            if (!isfinite(y[i])) {
                int k = 0;
                for (int j = 1; j < NX; ++j)
                    if (fabs(d->x[j]) > fabs(d->x[k])) k = j;
                memcpy(d->x, x_saved, sizeof x_saved);
                LOG_ERROR(inst, "fmi2DoStep: over the step from t = %.16g s to t = %.16g s the "
                          "output y[%d] would become %g (not finite; largest state x[%d] (%s) = "
                          "%.16g); the step is rejected and the state stays at t = %.16g s",
                          t, t_end, i + 1, y[i], k + 1, plant_state_names[k], d->x[k], t);
                return fmi2Error;
            }
        }
    }
    d->time = t_end;
    d->steps_done += 1;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    LOG_ERROR(inst, "fmi2CancelStep: fmi2DoStep always completes synchronously, there is no "
              "step to cancel");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    Instance *inst = (Instance *)c;
    (void)value;
    if (!inst) return fmi2Error;
    log_message(inst, fmi2Discard, "logStatusWarning", "fmi2GetStatus: status kind %d is not available (doStep is never pending)",
              (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    if (s == fmi2LastSuccessfulTime && value != NULL) {
        *value = inst->d.time;
        return fmi2OK;
    }
    log_message(inst, fmi2Discard, "logStatusWarning", "fmi2GetRealStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    Instance *inst = (Instance *)c;
    (void)value;
    if (!inst) return fmi2Error;
    log_message(inst, fmi2Discard, "logStatusWarning", "fmi2GetIntegerStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    if (s == fmi2Terminated && value != NULL) {
        *value = fmi2False; /* the plant never asks to stop */
        return fmi2OK;
    }
    log_message(inst, fmi2Discard, "logStatusWarning", "fmi2GetBooleanStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    Instance *inst = (Instance *)c;
    (void)value;
    if (!inst) return fmi2Error;
    log_message(inst, fmi2Discard, "logStatusWarning", "fmi2GetStringStatus: status kind %d is not available", (int)s);
    return fmi2Discard;
}
