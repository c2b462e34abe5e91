/*
 * fdf_filter.h -- the fault detection filter in C: a port of the runtime kernel
 * (fdf_fmu/runtime) for one flight, split by stage like the kernel:
 *
 *   fdf_bank.c       the filter bank product, the moving mean squares, the adaptive or
 *                    fixed threshold, the alarms, the latched detection, the purity
 *                    (runtime/kernel.py, runtime/evaluation.py: measures, detect);
 *   fdf_isolation.c  the isolation search (runtime/evaluation.py: isolate);
 *   fdf_estimator.c  the fault-degree estimator and its error bar (runtime/estimator.py);
 *   fdf_diagnosis.c  the hypothesis-tested diagnosis (runtime/diagnosis.py);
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
/* alignment state: three observers, the previous sample, the previous and this step's
 * input-term corrections (runtime/alignment.py) */
#define FDF_AS (5 * FDF_N + FDF_MU + FDF_MY)
#define FDF_AROWS (FDF_AS + 3 * FDF_MY)
#define FDF_ACOLS (FDF_AS + FDF_MU + FDF_MY)
#define FDF_DG_NX (FDF_DG_NSIG + 1)          /* diagnosis rows: [C sig + direct, eps] */
#define FDF_NACT_ALLOC (FDF_NACT > 0 ? FDF_NACT : 1)
/* uncertain airframe entries propagated into the degrees' errors (at least one slot) */
#define FDF_DG_NUNC_ALLOC (FDF_DG_NUNC > 0 ? FDF_DG_NUNC : 1)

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
    /* diagnosis (runtime/diagnosis.py DiagnosisState): observer, signatures, windows */
    double dg_xh[FDF_NA];
    /* (n_a, nuisances + q): biases, input lags, output latencies (the lags with
     * lag_nuisances only), surfaces */
    double dg_sig[FDF_NA * FDF_DG_NSIG];
    double dg_est_gram[FDF_DG_P1 * FDF_DG_P1];  /* the estimation window */
    double dg_est_psi[FDF_NA * FDF_NA];
    double dg_blk_fx[FDF_NA * FDF_DG_NX];      /* the current block's sums */
    double dg_blk_xx[FDF_DG_NX * FDF_DG_NX];
    double dg_blk_ff[FDF_NA * FDF_NA];          /* sum of (W C Pi_j)^T (W C Pi_j) */
    double dg_blk_pi[FDF_NA * FDF_NA];          /* Pi_j: the error transition from the
                                                 * block's start (identity when empty) */
    double dg_prev_u[FDF_MU];                   /* the previous step's inputs */
    /* the predictor error's sensitivity to each uncertain airframe entry (P x n_a), and
     * the surfaces' signature rows times it summed over the estimation window and the
     * current block (q x P) */
    double dg_usig[FDF_DG_NUNC_ALLOC * FDF_NA];
    double dg_est_unc[FDF_Q * FDF_DG_NUNC_ALLOC], dg_blk_unc[FDF_Q * FDF_DG_NUNC_ALLOC];
    double dg_degree[FDF_Q], dg_std[FDF_Q];     /* at the last evaluation */
    double dg_detectable[FDF_Q];                /* detectable degrees, same (NAN: none) */
    double dg_est_energy, dg_blk_energy;        /* whitened energy of the predicted y */
    double dg_decided_time, dg_pend_time, dg_detection_time; /* NAN: never */
    double act[FDF_NACT_ALLOC];                 /* actuator states (inputs: commands) */
    /* the delay line aligning [u, y] (runtime/latency.py), newest sample first */
    double delay[FDF_DLEN * (FDF_MU + FDF_MY)];
    int dg_age[FDF_NW];                         /* samples per window (< 0: not started) */
    int dg_est_age, dg_hyp, dg_code, dg_pend_hyp, dg_pend_code, dg_detected, dg_tick;
    int dg_candidate[FDF_Q];
    int dg_refuted[FDF_DG_H];                   /* hypotheses contradicted: not adopted again */
    /* the windows last: they change only when a block completes, so a step that does
     * not complete one copies the state up to here (FDF_STATE_HEAD) */
    double dg_psi[FDF_NW][FDF_NA * FDF_NA];     /* free-response states of the windows */
    double dg_gram[FDF_NW][FDF_DG_P1 * FDF_DG_P1];
    double dg_energy[FDF_NW];
    double dg_unc[FDF_NW][FDF_Q * FDF_DG_NUNC_ALLOC];
} FdfState;
#define FDF_STATE_HEAD offsetof(FdfState, dg_psi)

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
    /* the diagnosis: degrees of the damaged surfaces (NAN elsewhere) and their status */
    double dg_degree[FDF_Q], dg_std[FDF_Q], dg_est_time, dg_score, dg_fit;
    int dg_status[FDF_Q], damaged[FDF_Q];
    double bank_u[FDF_MU], bank_y[FDF_MY]; /* what the bank took: positions, aligned */
    double bank_corr[FDF_N];                /* and its input-term correction */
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
extern const double fdf_dg_Phi[FDF_NSTEPS][FDF_NA * FDF_NA];
extern const double fdf_dg_Gam[FDF_NSTEPS][FDF_NA * FDF_MU];
extern const double fdf_dg_K[FDF_NSTEPS][FDF_NA * FDF_MY];
extern const double fdf_dg_G[FDF_NSTEPS][FDF_NA * FDF_NA];
extern const double fdf_dg_W[FDF_NSTEPS][FDF_MY * FDF_MY];
extern const double fdf_dg_WC[FDF_NSTEPS][FDF_MY * FDF_NA];
extern const double fdf_dg_bias[FDF_NSTEPS][FDF_NA * FDF_MY];
extern const double fdf_dg_sgam[FDF_NSTEPS][FDF_NA * FDF_Q];
extern const double fdf_dg_lag_in[FDF_NSTEPS][FDF_NA * FDF_MU];
/* per actuator time-scale nuisance j, its drive D_j (NA x NA) on Ac xh + Bc u */
#define FDF_DG_NACT_SCALE_ALLOC (FDF_DG_NACT_SCALE > 0 ? FDF_DG_NACT_SCALE : 1)
extern const double fdf_dg_act[FDF_NSTEPS][FDF_DG_NACT_SCALE_ALLOC * FDF_NA * FDF_NA];
/* per uncertain airframe entry p, the first-order change of the sampled Phi and Gam */
extern const double fdf_dg_unc_x[FDF_NSTEPS][FDF_DG_NUNC_ALLOC * FDF_NA * FDF_NA];
extern const double fdf_dg_unc_u[FDF_NSTEPS][FDF_DG_NUNC_ALLOC * FDF_NA * FDF_MU];
extern const double fdf_act_Phi[FDF_NSTEPS][FDF_NACT_ALLOC * FDF_NACT_ALLOC];
extern const double fdf_act_Gam[FDF_NSTEPS][FDF_NACT_ALLOC * FDF_MU];
extern const double fdf_act_C[FDF_NSTEPS][FDF_MU * FDF_NACT_ALLOC];
extern const double fdf_act_D[FDF_NSTEPS][FDF_MU * FDF_MU];
/* the airframe's exact input term over a step less Gam delta (ActuatorLine.correction) */
extern const double fdf_act_Ex[FDF_NSTEPS][FDF_N * FDF_NACT_ALLOC];
extern const double fdf_act_Eu[FDF_NSTEPS][FDF_N * FDF_MU];
extern const double fdf_dg_C[FDF_MY * FDF_NA], fdf_dg_D[FDF_MY * FDF_MU];
extern const double fdf_dg_Ac[FDF_NA * FDF_NA], fdf_dg_Bc[FDF_NA * FDF_MU];
extern const double fdf_dg_prior[FDF_DG_NN];
extern const int fdf_dg_input_index[FDF_Q];
extern const int fdf_dg_pairs[2 * FDF_DG_NPAIR + 1];
extern const int fdf_dg_members[FDF_DG_H * FDF_Q];
extern const int fdf_dg_slots[2 * FDF_DG_H];
extern const int fdf_dg_size[FDF_DG_H - 1];
extern const int fdf_delay_lag[FDF_MU + FDF_MY];
extern const int fdf_surface_filter[FDF_Q];
extern const int fdf_input_index[FDF_Q];
extern const int fdf_orders[FDF_Q];
extern const double fdf_lo[FDF_MU + FDF_MY], fdf_hi[FDF_MU + FDF_MY];
extern const double fdf_T0[FDF_Q], fdf_k[FDF_Q], fdf_fixed[FDF_Q];
/* per surface: the factor on degree_model_error_level of its standard error */
extern const double fdf_dg_degree_weight[FDF_Q];
extern const double fdf_whiten[FDF_MY], fdf_noise_p[FDF_Q], fdf_noise_r[FDF_Q];
extern const double fdf_align_whiten[FDF_MY];
extern const char *const fdf_input_names[FDF_MU];
extern const char *const fdf_output_names[FDF_MY];

/* The parameters (runtime/settings.py TUNABLE), in the FMU's order. */
typedef struct {
    const char *name;
    double start, min, max;      /* min = -HUGE_VAL, max = HUGE_VAL: unbounded */
    unsigned char integer, min_exclusive;
    unsigned char built;         /* fixed at build (settings.DIAGNOSIS_STRUCTURE) */
} FdfParameter;
extern const FdfParameter fdf_parameters[FDF_NPARAM];

/* stages */
void fdf_reset(FdfState *st);
/* out = M [s; u; y] with M row-major (rows x (ns + FDF_MU + FDF_MY)): one step's linear
 * part for the bank and for the pairing check alike */
void fdf_stacked_product(const double *M, int rows, const double *s, int ns,
                         const double *u, const double *y, double *out);
/* corr: added to every filter's prediction (the airframe's exact input term) */
void fdf_bank(const FdfState *prev, FdfState *next, FdfStep *step, const double *u,
              const double *y, const double *corr);
void fdf_isolation(const FdfState *prev, FdfState *next, FdfStep *step);
void fdf_estimator(const FdfState *prev, FdfState *next, FdfStep *step, const double *u);
void fdf_advance_clock(const FdfState *prev, FdfState *next, double h);
/* a step whose sample is not used: 0 if the prediction is finite */
int fdf_skip(const FdfState *prev, FdfState *next, const double *u, double h, int design);
/* An evaluation's work space (fdf_evaluation_work_size() bytes, double-aligned): kept
 * off the stack, it grows with the windows */
typedef struct FdfEvaluationWork FdfEvaluationWork;
size_t fdf_evaluation_work_size(void);
void fdf_diagnosis(const FdfState *prev, FdfState *next, FdfStep *step, const double *u,
                   const double *y, FdfEvaluationWork *work);
/* the step after prev completes a block (updates and evaluates the windows) */
int fdf_diagnosis_evaluates(const FdfState *prev);
void fdf_diagnosis_predict(const FdfState *prev, FdfState *next, const double *u, int design);
int fdf_diagnosis_problem(const FdfState *st, char *why, size_t size);
void fdf_actuator_positions(const FdfState *prev, FdfState *next, const double *u, int design,
                            double *delta, double *corr);
/* u and y aligned by the delay line into x (m_u + m_y); the line of next advanced */
void fdf_delay_push(const FdfState *prev, FdfState *next, const double *u, const double *y,
                    double *x);
/* corr: the bank's input-term correction of this step (FdfStep.bank_corr) */
int fdf_alignment(FdfAlignment *a, const double *u, const double *y, const double *corr,
                  int design, double h);

/* A parameter value's problem ("" if none) into why. */
int fdf_parameter_problem(int p, double value, char *why, size_t size);
/* A restored state's problem: 0, or 1 with the field and the value named. */
int fdf_state_problem(const FdfState *st, char *why, size_t size);
int fdf_alignment_problem(const FdfAlignment *a, char *why, size_t size);

#endif /* FDF_FILTER_H */
