/*
 * fdf_model.c -- the filter as the glue's model (fmi2_glue.h): the FMU variables of the
 * interface contract, the parameters, the stages of a step in order, the refused
 * samples and the checks of a restored state (what fdf_fmu/fmu/filter_slave.py adds to
 * the kernel).
 *
 * A doStep whose sample cannot be used (an input not finite or outside its plausible
 * range, a step that would make the state non-finite) returns fmi2Warning: the step is
 * done without the sample (the filter predicts over it, fdf_skip), so the master goes on
 * with the next one, as every FMI master does after a warning (fmi2Discard would tell it
 * the step was not done: fmpy retries it, or stops); rejected_samples counts it and
 * error_message and the logger say why.  A parameter that was refused and not set again
 * returns fmi2Discard (the step is predicted over as well, and the master should set
 * it); a sample that cannot be skipped, fmi2Error.  Every other refused call is
 * fmi2Error (fmi2_glue.c).
 */

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "fmi2_glue.h"
#include "fdf_filter.h"

struct GlueModel {
    double values[GLUE_N_VARIABLES];  /* Real, Integer and Boolean values by vr */
    char message[GLUE_MESSAGE_SIZE];  /* error_message */
    double start_time;
    FdfState k;
    FdfAlignment align;
    double last_u[FDF_MU];            /* the commands of the last used sample */
    int rejected[FDF_NPARAM];         /* a refused parameter value: doStep is refused */
    double rejected_value[FDF_NPARAM];
#ifdef GLUE_PROBE
    double probe[GLUE_PROBE_N];       /* test builds only: see glue_model_probe */
#endif
};

size_t glue_model_size(void) { return sizeof(GlueModel); }
/* the scratch holds the step's new state while it is computed, then the diagnosis's
 * evaluation work space: with the windows' Gram matrices and scores both are too large
 * for an importer's thread stack (an FdfState's size keeps the work double-aligned) */
size_t glue_model_scratch_size(void) { return sizeof(FdfState) + fdf_evaluation_work_size(); }
static FdfEvaluationWork *evaluation_work(FdfState *next)
{
    return (FdfEvaluationWork *)(void *)(next + 1);
}

void glue_model_reset(GlueModel *m)
{
    memset(m, 0, sizeof *m);
    memcpy(m->values, fdf_start_values, sizeof m->values);
    fdf_reset(&m->k);
}

void glue_model_start(GlueModel *m, double start_time)
{
    /* the kernel counts time from 0; the FMU reports it on the importer's clock */
    m->start_time = start_time;
    m->values[FDF_VR_RESIDUAL_TIME] = start_time;
}

double glue_model_get(const GlueModel *m, unsigned vr) { return m->values[vr]; }

const char *glue_model_get_string(const GlueModel *m, unsigned vr)
{
    (void)vr;  /* error_message is the only String */
    return m->message;
}

void glue_model_set_input(GlueModel *m, unsigned vr, double value) { m->values[vr] = value; }

/* Inputs are taken as they are (doStep checks the sample).  A parameter value the filter
 * refuses makes the whole call set nothing; it is remembered, so that doStep is refused
 * until the parameter is set to a valid value, and the instance stays usable. */
int glue_model_check_values(GlueModel *m, GlueInstance *inst,
                            const fmi2ValueReference vr[], size_t nvr, const void *values,
                            GlueType type, char *why, size_t size)
{
    size_t i;
    int refused = 0;
    (void)why; (void)size;
    for (i = 0; i < nvr; i++) {
        char problem[GLUE_MESSAGE_SIZE];
        int p = (int)vr[i] - FDF_VR_PARAMETERS;
        double value = glue_value(values, type, i);
        if (p < 0 || p >= FDF_NPARAM || !fdf_parameter_problem(p, value, problem, sizeof problem))
            continue;
        m->rejected[p] = 1;
        m->rejected_value[p] = value;
        glue_log(inst, fmi2Error, "parameter %s = %.17g rejected: %s; nothing of this call is "
                 "set, and doStep is refused until it is set to a valid value",
                 fdf_parameters[p].name, value, problem);
        refused = 1;
    }
    return refused ? GLUE_REFUSED_BY_MODEL : 0;
}

void glue_model_set_message(GlueModel *m, const char *text)
{
    snprintf(m->message, sizeof m->message, "%s", text);
}

/* A refused sample: counted (up to the largest fmi2Integer, where the count stays), and
 * the outputs it holds are not current. */
void glue_model_step_refused(GlueModel *m)
{
    if (m->values[FDF_VR_REJECTED_SAMPLES] < 2147483647.0)
        m->values[FDF_VR_REJECTED_SAMPLES] += 1;
    m->values[FDF_VR_OUTPUTS_CURRENT] = 0.0;
}

void glue_model_failed(GlueModel *m) { m->values[FDF_VR_OUTPUTS_CURRENT] = 0.0; }

fmi2Status glue_model_set_parameter(GlueModel *m, GlueInstance *inst, unsigned vr, double value)
{
    char why[GLUE_MESSAGE_SIZE];
    int p = (int)vr - FDF_VR_PARAMETERS;
    if (p < 0 || p >= FDF_NPARAM) {
        glue_log(inst, fmi2Error, "variable %s cannot be set; ignored", glue_variables[vr].name);
        return fmi2Error;
    }
    if (fdf_parameter_problem(p, value, why, sizeof why)) {  /* checked before, kept safe */
        glue_log(inst, fmi2Error, "parameter %s = %.17g rejected: %s", fdf_parameters[p].name,
                 value, why);
        return fmi2Error;
    }
    m->rejected[p] = 0;
    m->k.settings[p] = value;
    m->values[vr] = value;
    return fmi2OK;
}

int glue_model_initialized(const GlueModel *m, char *why, size_t size)
{
    int p;
    for (p = 0; p < FDF_NPARAM; p++)
        if (m->rejected[p] && glue_variables[FDF_VR_PARAMETERS + p].fixed) {
            snprintf(why, size, "parameter %s = %.17g was rejected and is fixed after "
                     "initialisation, so no valid value could be set any more (fmi2Reset, "
                     "then set a valid one)", fdf_parameters[p].name, m->rejected_value[p]);
            return 0;
        }
    return 1;
}

/* The shipped design of step h (-1 if none): a step within 1e-9 (relative) of a shipped
 * one is that step, as in the kernel (importers counting integer nanoseconds). */
static int design_of(double h)
{
    int s;
    for (s = 0; s < FDF_NSTEPS; s++)
        if (fabs(h - fdf_steps[s]) <= 1e-9 * fdf_steps[s])
            return s;
    return -1;
}

int glue_model_step_allowed(const GlueModel *m, double h, char *why, size_t size)
{
    size_t used;
    int s;
    (void)m;
    if (design_of(h) >= 0)
        return 1;
    if (!(h > 0)) {
        snprintf(why, size, "step size h must be a positive finite number, got %.17g", h);
        return 0;
    }
    /* 15 digits: the steps as they were given (0.015, not 0.014999999999999999) */
    used = (size_t)snprintf(why, size, "step size h = %.15g is not one this FMU was built for; "
                            "allowed:", h);
    for (s = 0; s < FDF_NSTEPS && used < size; s++)
        used += (size_t)snprintf(why + used, size - used, "%s %.15g", s ? "," : "", fdf_steps[s]);
    if (used < size)
        snprintf(why + used, size - used, " (rebuild with fdf-fmu build --step to add one)");
    return 0;
}

/* Why the sample [u, y] cannot be used ("" if it can): the kernel's checks in its
 * order, first a non-finite u, then y, then the first value outside its range. */
static void sample_problem(const double *u, const double *y, char *why, size_t size)
{
    int i;
    why[0] = '\0';
    for (i = 0; i < FDF_MU; i++)
        if (!isfinite(u[i])) {
            snprintf(why, size, "u[%d] (%s) is %g: inputs must be finite", i + 1,
                     fdf_input_names[i], u[i]);
            return;
        }
    for (i = 0; i < FDF_MY; i++)
        if (!isfinite(y[i])) {
            snprintf(why, size, "y[%d] (%s) is %g: inputs must be finite", i + 1,
                     fdf_output_names[i], y[i]);
            return;
        }
    for (i = 0; i < FDF_MU + FDF_MY; i++) {
        double x = i < FDF_MU ? u[i] : y[i - FDF_MU];
        if (!(x >= fdf_lo[i] && x <= fdf_hi[i])) {
            int k = i < FDF_MU ? i : i - FDF_MU;
            snprintf(why, size, "%s[%d] (%s) is %.17g, outside its plausible range [%.17g, "
                     "%.17g]: the sample is refused",
                     i < FDF_MU ? "u" : "y", k + 1,
                     i < FDF_MU ? fdf_input_names[k] : fdf_output_names[k], x, fdf_lo[i],
                     fdf_hi[i]);
            return;
        }
    }
}

static double or_sentinel(double x, double sentinel) { return x != x ? sentinel : x; }

/* The step's values into the output variables, in the contract's surface numbering:
 * the decisions and degrees from the diagnosis, eq. 20 from the seed's estimator. */
static void publish(GlueModel *m, const FdfStep *st)
{
    double *v = m->values, t0 = m->start_time;
    const FdfState *k = &m->k;
    int c, i, single = k->dg_code == 1;
    for (i = 0; i < FDF_MU; i++) {
        c = fdf_columns[i];
        if (c < 0)
            continue;  /* not monitored: stays at its start value */
        v[FDF_VR_RESIDUAL_MEASURE + i] = st->measure[c];
        v[FDF_VR_THRESHOLD + i] = st->threshold[c];
        v[FDF_VR_ALARM + i] = st->alarm[c];
        v[FDF_VR_FAULT_DEGREE + i] = or_sentinel(st->dg_degree[c], FDF_NO_ESTIMATE);
        v[FDF_VR_FAULT_DEGREE_STATUS + i] = st->dg_status[c];
        v[FDF_VR_FAULT_DEGREE_STD + i] = or_sentinel(st->dg_std[c], FDF_NO_ESTIMATE);
        v[FDF_VR_FAULT_DEGREE_PAPER + i] = or_sentinel(st->degree_paper[c], FDF_NO_ESTIMATE);
        v[FDF_VR_PURITY + i] = st->purity[c];
        v[FDF_VR_DAMAGED + i] = st->damaged[c];
        v[FDF_VR_CANDIDATE + i] = k->dg_candidate[c];
        v[FDF_VR_DETECTABLE_DEGREE + i] = or_sentinel(k->dg_detectable[c], FDF_NO_ESTIMATE);
    }
    v[FDF_VR_INPUT_MEASURE] = st->input_measure;
    /* hypotheses 1..q are the single surfaces (bank order) */
    v[FDF_VR_ISOLATION_TIME] = single ? t0 + k->dg_decided_time : FDF_NOT_DETECTED;
    v[FDF_VR_FAULT_DETECTED] = k->dg_detected;
    v[FDF_VR_ISOLATED_SURFACE] = fdf_codes[single ? k->dg_hyp : 0];
    v[FDF_VR_DETECTION_TIME] = k->dg_detected ? t0 + k->dg_detection_time : FDF_NOT_DETECTED;
    v[FDF_VR_DIAGNOSIS] = k->dg_code;
    v[FDF_VR_RESIDUAL_TIME] = t0 + st->time;
    v[FDF_VR_OUTPUTS_CURRENT] = 1.0;
    for (i = 0; i < FDF_R; i++)
        v[FDF_VR_RESIDUAL + i] = st->prod[FDF_NZ + i];
}

/* The u/y pairing check after a used sample: a skew is reported when it appears and
 * kept in error_message while it lasts; else the message is emptied. */
static void check_alignment(GlueModel *m, GlueInstance *inst, const FdfStep *step,
                            int design, double t, double h)
{
    int before = m->align.skew;
    int skew = fdf_alignment(&m->align, step->bank_u, step->bank_y, step->bank_corr, design, h);
    if (!skew) {
        m->message[0] = '\0';
        return;
    }
    if (skew != before)
        glue_log(inst, fmi2Warning, "doStep(t = %.17g, h = %.17g): model mismatch: %s", t, h,
                 skew > 0 ? FDF_SKEW_EARLY : FDF_SKEW_LATE);
    snprintf(m->message, sizeof m->message, "model mismatch: %s",
             skew > 0 ? FDF_SKEW_EARLY : FDF_SKEW_LATE);
}

/* One kernel step; 0 and the state committed, or 1 with the reason. */
static int kernel_step(GlueModel *m, FdfState *next, const double *u, const double *y,
                       double h, int design, FdfStep *step, char *why, size_t size)
{
    double x[FDF_MU + FDF_MY], delta[FDF_MU], corr[FDF_N];
    /* the windows are copied only when this step updates them */
    size_t used = fdf_diagnosis_evaluates(&m->k) ? sizeof *next : FDF_STATE_HEAD;
    memset(step, 0, sizeof *step);
    step->h = h;
    step->design = design;
    sample_problem(u, y, why, size);
    if (why[0] != '\0')
        return 1;
    memcpy(next, &m->k, used);
    if (FDF_DLEN > 1) {  /* declared latency: every stage sees the aligned sample */
        fdf_delay_push(&m->k, next, u, y, x);
        u = x;
        y = x + FDF_MU;
    }
    /* the bank runs on the surface positions, the diagnosis on the inputs */
    fdf_actuator_positions(&m->k, next, u, design, delta, corr);
    memcpy(step->bank_u, delta, sizeof delta);
    memcpy(step->bank_y, y, sizeof step->bank_y);
    memcpy(step->bank_corr, corr, sizeof step->bank_corr);
    fdf_bank(&m->k, next, step, delta, y, corr);
    fdf_isolation(&m->k, next, step);
    fdf_estimator(&m->k, next, step, delta);
    fdf_diagnosis(&m->k, next, step, u, y, evaluation_work(next));
    if (!step->finite) {
        snprintf(why, size, "numerical failure at t = %.17g: the step would make the filter "
                 "state non-finite (u and y within range)", m->k.t);
        return 1;
    }
    fdf_advance_clock(&m->k, next, h);
    memcpy(&m->k, next, used);
    return 0;
}

/* After a refused sample: predict over the step without it, with this step's commands,
 * else the last used ones; 0 if one of them could be used. */
static int skip(GlueModel *m, FdfState *next, const double *u, double h, int design,
                char *what, size_t size)
{
    char why[GLUE_MESSAGE_SIZE];
    const double *commands[2];
    int c;
    commands[0] = u;
    commands[1] = m->last_u;
    if (FDF_DLEN > 1) {  /* as the kernel's skip() */
        snprintf(what, size, "; the step cannot be skipped either (a sample cannot be skipped "
                 "with a declared measurement delay (the delay line would lose its "
                 "alignment); the state is unchanged): the filter stays where it was");
        return 1;
    }
    for (c = 0; c < 2; c++) {
        sample_problem(commands[c], fdf_mid_outputs, why, sizeof why);
        if (why[0] == '\0' && fdf_skip(&m->k, next, commands[c], h, design) == 0) {
            m->k = *next;
            snprintf(what, size, "; the sample is not used: the filter predicted over the "
                     "step%s and goes on with the next one",
                     c ? " with the last valid commands" : "");
            return 0;
        }
    }
    snprintf(what, size, "; the step cannot be skipped either: the filter stays where it was");
    return 1;
}

fmi2Status glue_model_do_step(GlueModel *m, GlueInstance *inst, double t, double h)
{
    char why[GLUE_MESSAGE_SIZE], what[GLUE_MESSAGE_SIZE];
    double u[FDF_MU], y[FDF_MY];
    FdfStep step;
    fmi2Status status;
    FdfState *next = glue_scratch(inst);  /* the step's new state */
    int design = design_of(h), p, refused, bad_parameter;
    memcpy(u, m->values + FDF_VR_U, sizeof u);
    memcpy(y, m->values + FDF_VR_Y, sizeof y);
    why[0] = '\0';
    for (p = 0; p < FDF_NPARAM && why[0] == '\0'; p++)
        if (m->rejected[p])
            snprintf(why, sizeof why, "parameter %s = %.17g was rejected (set a valid value)",
                     fdf_parameters[p].name, m->rejected_value[p]);
    bad_parameter = why[0] != '\0';
    refused = bad_parameter || kernel_step(m, next, u, y, h, design, &step, why, sizeof why);
    if (!refused) {
        memcpy(m->last_u, u, sizeof u);
        publish(m, &step);
#ifdef GLUE_PROBE
        m->probe[0] = step.dg_score;
        m->probe[1] = step.dg_fit;
        m->probe[2] = m->k.isolated;
#endif
        check_alignment(m, inst, &step, design, t, h);
        return fmi2OK;
    }
#ifdef GLUE_PROBE
    m->probe[0] = m->probe[1] = NAN;
    m->probe[2] = m->k.isolated;
#endif
    glue_model_step_refused(m);
    if (skip(m, next, u, h, design, what, sizeof what)) {
        glue_log(inst, fmi2Error, "doStep(t = %.17g, h = %.17g) refused: %s%s", t, h, why, what);
        return fmi2Error;
    }
    status = bad_parameter ? fmi2Discard : fmi2Warning;
    glue_log(inst, status, "doStep(t = %.17g, h = %.17g) refused: %s%s", t, h, why, what);
    return status;
}

int glue_model_check(const GlueModel *m, const GlueInstance *inst, char *why, size_t size)
{
    int vr, p;
    (void)inst;  /* co-simulation only */
    if (memchr(m->message, '\0', sizeof m->message) == NULL)
        return snprintf(why, size, "error_message is not terminated"), 1;
    if (!isfinite(m->start_time))
        return snprintf(why, size, "state start_time %.17g is not finite", m->start_time), 1;
    for (vr = 0; vr < GLUE_N_VARIABLES; vr++) {
        double v = m->values[vr];
        int type = glue_variables[vr].type;
        if ((type == GLUE_BOOLEAN && v != 0.0 && v != 1.0) ||
            (type == GLUE_INTEGER && !(isfinite(v) && v == floor(v) && fabs(v) < 2147483648.0)))
            return snprintf(why, size, "state value of %s is %.17g, not a %s",
                            glue_variables[vr].name, v,
                            type == GLUE_BOOLEAN ? "Boolean" : "Integer"), 1;
    }
    for (p = 0; p < FDF_NPARAM; p++) {
        if (m->rejected[p] != 0 && m->rejected[p] != 1)
            return snprintf(why, size, "state 'rejected' is not a flag"), 1;
        if (m->values[FDF_VR_PARAMETERS + p] != m->k.settings[p])
            return snprintf(why, size, "the state's %s = %.17g is not the value its filter "
                            "state runs with (%.17g)", fdf_parameters[p].name,
                            m->values[FDF_VR_PARAMETERS + p], m->k.settings[p]), 1;
    }
    for (p = 0; p < FDF_MU; p++)
        if (!isfinite(m->last_u[p]))
            return snprintf(why, size, "state 'last_u' must be %d finite numbers", FDF_MU), 1;
    return fdf_state_problem(&m->k, why, size) || fdf_alignment_problem(&m->align, why, size);
}

#ifdef GLUE_PROBE
/* Test builds only (compiled with -DGLUE_PROBE; the shipped binary has no probe): the
 * last step's values that are the kernel's diagnostics but no FMU variable -- the
 * diagnosis score and fit (NAN between evaluations, as the kernel's) and the seed's
 * latched isolation (bank order, 0 none). */
void glue_model_probe(const GlueModel *m, double *out)
{
    memcpy(out, m->probe, sizeof m->probe);
}
#endif
