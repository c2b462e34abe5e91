/*
 * fdf_filter.h -- the fault detection filter in C: a port of the runtime kernel
 * (fdf_fmu/runtime) for one flight, split by stage like the kernel:
 *
 *   fdf_bank.c       the filter bank product, the moving mean squares, the adaptive or
 *                    fixed threshold, the alarms, the latched detection, the purity
 *                    (runtime/kernel.py, runtime/evaluation.py: measures, detect);
 *   fdf_isolation.c  the isolation search (runtime/evaluation.py: isolate);
 *   fdf_estimator.c  the fault-degree estimator and its error bar (runtime/estimator.py);
 *   fdf_alignment.c  the u/y pairing check (runtime/alignment.py);
 *   fdf_model.c      the stages in order, the FMU variables, parameters and state checks
 *                    (what fdf_fmu/fmu/filter_slave.py adds to the kernel).
 *
 * A decision stage is a function (const FdfState *prev, FdfState *next, FdfStep *step):
 * it reads the previous state and what the earlier stages of this step wrote into step,
 * and writes only its own fields of next and step.  One more stage is one more such
 * function and one line in fdf_model.c.
 *
 * The data (filter_data.c) and the dimensions (filter_config.h) are generated from the
 * detector spec and the interface contract by fdf_fmu/fmu/native.py; the step constants
 * are the kernel's own Discretisation for every shipped step size.
 */
#ifndef FDF_FILTER_H
#define FDF_FILTER_H

#include <stddef.h>

#include "filter_config.h"

#define FDF_NZ (FDF_NF * FDF_N)             /* filter states, all filters stacked */
#define FDF_R (FDF_NF * FDF_MY)             /* residuals, all filters stacked */
#define FDF_NROW (FDF_NZ + FDF_R + 2 * FDF_Q) /* rows of the product: z', r, a, p */
#define FDF_NCOL (FDF_NZ + FDF_MU + FDF_MY) /* [z, u, y] */
#define FDF_NS (2 * FDF_Q + 1 + FDF_NF)     /* moving mean squares [Sa, Su, Sp, Sr] */
#define FDF_NTH (FDF_V + 1)                 /* estimator parameters [a (v), Z] */
#define FDF_AS (3 * FDF_N + FDF_MU + FDF_MY) /* alignment state */
#define FDF_AROWS (FDF_AS + 3 * FDF_MY)
#define FDF_ACOLS (FDF_AS + FDF_MU + FDF_MY)

/* fault_degree_status values (runtime/estimator.py) */
enum { FDF_DEGREE_NONE = 0, FDF_DEGREE_ESTIMATING = 1, FDF_DEGREE_VALID = 2,
       FDF_DEGREE_OUT_OF_RANGE = 3 };

/* The kernel state between steps (runtime/kernel.py KernelState, one flight) and the
 * settings it runs with.  Plain data: copied for a state, checked when restored. */
typedef struct {
    double t, t_comp;            /* clock (Kahan sum of the steps) and its compensation */
    double z[FDF_NZ];
    double S[FDF_NS];
    double alarm_time[FDF_Q];
    int detected, cand, isolated; /* cand and isolated: 1-based bank surface, 0 none */
    double detection_time, cand_time, isolation_time; /* NAN before the event */
    /* estimator: Q = G^k T_i, e_ref, r_df, normal equations H theta = g, rr */
    double Q[FDF_N * FDF_V];
    double e_ref[FDF_N];
    double r_df[FDF_MY];
    double H[FDF_NTH * FDF_NTH];
    double g[FDF_NTH];
    double rr, count, est_time;  /* count = N m_y residual samples */
    double settings[FDF_NPARAM];
} FdfState;

/* The u/y pairing check's state (runtime/alignment.py AlignmentMonitor). */
typedef struct {
    double s[FDF_AS];
    double E[3];
    double held;
    int candidate, skew;
} FdfAlignment;

/* One step's values (runtime/kernel.py StepOutput), bank order. */
typedef struct {
    double h;
    int design;                  /* index of the shipped step size */
    double time;
    double prod[FDF_NROW];       /* [z', r, a, p] */
    double measure[FDF_Q], threshold[FDF_Q], purity[FDF_Q];
    int alarm[FDF_Q];
    double input_measure;
    int searching, isolated_now; /* searching: detected, not yet isolated */
    double degree[FDF_Q], degree_std[FDF_Q], degree_paper[FDF_Q];
    int status[FDF_Q];
    int finite;                  /* every new state value is finite */
} FdfStep;

/* Generated data (filter_data.c) */
extern const double fdf_steps[FDF_NSTEPS];
extern const double fdf_M[FDF_NSTEPS][FDF_NROW * FDF_NCOL];
extern const double fdf_Phi[FDF_NSTEPS][FDF_N * FDF_N];
extern const double fdf_Gam[FDF_NSTEPS][FDF_N * FDF_MU];
extern const double fdf_G[FDF_NSTEPS][FDF_Q][FDF_N * FDF_N];
extern const double fdf_gamma[FDF_NSTEPS][FDF_Q][FDF_N];
extern const double fdf_T[FDF_NSTEPS][FDF_Q][FDF_N * FDF_V];
extern const double fdf_align_K[FDF_NSTEPS][FDF_AROWS * FDF_ACOLS];
extern const double fdf_align_beta[FDF_NSTEPS];
extern const double fdf_C[FDF_MY * FDF_N];
extern const int fdf_surface_filter[FDF_Q];
extern const int fdf_input_index[FDF_Q];
extern const int fdf_orders[FDF_Q];
extern const double fdf_lo[FDF_MU + FDF_MY], fdf_hi[FDF_MU + FDF_MY];
extern const double fdf_T0[FDF_Q], fdf_k[FDF_Q], fdf_fixed[FDF_Q];
extern const double fdf_whiten[FDF_MY], fdf_noise_p[FDF_Q], fdf_noise_r[FDF_Q];
extern const double fdf_align_whiten[FDF_MY];
extern const char *const fdf_input_names[FDF_MU];
extern const char *const fdf_output_names[FDF_MY];

/* The parameters (runtime/settings.py TUNABLE), in the FMU's order. */
typedef struct {
    const char *name;
    double start, min, max;      /* min = -HUGE_VAL, max = HUGE_VAL: unbounded */
    unsigned char integer, min_exclusive;
} FdfParameter;
extern const FdfParameter fdf_parameters[FDF_NPARAM];

/* stages */
void fdf_reset(FdfState *st);
/* out = M [s; u; y] with M row-major (rows x (ns + FDF_MU + FDF_MY)): one step's linear
 * part for the bank and for the pairing check alike */
void fdf_stacked_product(const double *M, int rows, const double *s, int ns,
                         const double *u, const double *y, double *out);
void fdf_bank(const FdfState *prev, FdfState *next, FdfStep *step, const double *u,
              const double *y);
void fdf_isolation(const FdfState *prev, FdfState *next, FdfStep *step);
void fdf_estimator(const FdfState *prev, FdfState *next, FdfStep *step, const double *u);
void fdf_advance_clock(const FdfState *prev, FdfState *next, double h);
/* a step whose sample is not used: 0 if the prediction is finite */
int fdf_skip(const FdfState *prev, FdfState *next, const double *u, double h, int design);
int fdf_alignment(FdfAlignment *a, const double *u, const double *y, int design, double h);

/* A parameter value's problem ("" if none) into why. */
int fdf_parameter_problem(int p, double value, char *why, size_t size);
/* A restored state's problem: 0, or 1 with the field and the value named. */
int fdf_state_problem(const FdfState *st, char *why, size_t size);
int fdf_alignment_problem(const FdfAlignment *a, char *why, size_t size);

#endif /* FDF_FILTER_H */
