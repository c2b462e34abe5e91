/*
 * fmi2_glue.h -- the contract between the generic FMI 2.0 glue (fmi2_glue.c) and one
 * model (the Reference-FMUs split: a small model part over shared glue).  Both FMUs of
 * fdf-fmu use it: the filter (co-simulation) and the plant (model exchange and
 * co-simulation, GLUE_MODEL_EXCHANGE).
 *
 * The glue knows the variables only through the table the generator writes from the
 * FMU's interface contract (glue_variables[]: name, type, causality, variability, in
 * value-reference order, value reference = index).  It implements the FMI 2.0
 * state machines (co-simulation, and model exchange when configured), value-reference
 * and type checks, the refusal of settings the contract forbids (outputs, locals,
 * calculated parameters, fixed parameters after initialisation, tunable ones in
 * continuous-time mode, anything after fmi2Terminate), the continuity of the
 * communication points, logging, the error state FMI 2.0 prescribes after fmi2Error,
 * and the FMU state (get/set/serialize, validated before use).  Everything else is
 * the model's (the functions below).
 *
 * The model's data is plain data without pointers (GlueModel, of glue_model_size()
 * bytes): an FMU state is a copy of it and its serialization is its bytes behind a
 * header naming the GUID, so a state is refused unless it comes from this very build
 * and the model's own check (glue_model_check) accepts every field.  What the model
 * only computes with (caches, work space) is its scratch (glue_model_scratch_size()
 * bytes, zeroed at instantiation, no part of a state).
 */
#ifndef FDF_FMI2_GLUE_H
#define FDF_FMI2_GLUE_H

#include <stddef.h>

#include "fmi2Functions.h"
#include "glue_config.h"

/* glue_config.h (generated) must define:
 *   GLUE_MODEL_IDENTIFIER, GLUE_GUID   strings
 *   GLUE_N_VARIABLES                   number of variables (value references 0..N-1)
 *   GLUE_MESSAGE_SIZE                  bytes of a logged message (and of the failure)
 * and may define:
 *   GLUE_MODEL_EXCHANGE                also a model-exchange FMU (the functions at the end)
 *   GLUE_N_STATES                      its number of continuous states (>= 1)
 *   GLUE_ERROR_STATE 0                 a refused call changes nothing and the instance
 *                                      goes on (default 1: the FMI 2.0 error state)
 *   GLUE_GET_WHEN_INSTANTIATED 1       values may be read before initialisation
 *   GLUE_CHECKED_GET 1                 the model vets every value fmi2Get* is about to
 *                                      return (glue_model_check_get; default 0: none)
 */
#if !defined(GLUE_GUID) || !defined(GLUE_N_VARIABLES) || !defined(GLUE_MESSAGE_SIZE)
#error "glue_config.h must define GLUE_GUID, GLUE_N_VARIABLES and GLUE_MESSAGE_SIZE"
#endif
#ifndef GLUE_ERROR_STATE
#define GLUE_ERROR_STATE 1
#endif
#ifndef GLUE_GET_WHEN_INSTANTIATED
#define GLUE_GET_WHEN_INSTANTIATED 0
#endif
#ifndef GLUE_CHECKED_GET
#define GLUE_CHECKED_GET 0
#endif
#if defined(GLUE_MODEL_EXCHANGE) && (!defined(GLUE_N_STATES) || GLUE_N_STATES < 1)
#error "a model-exchange glue_config.h must define GLUE_N_STATES >= 1"
#endif

typedef enum { GLUE_REAL, GLUE_INTEGER, GLUE_BOOLEAN, GLUE_STRING } GlueType;
typedef enum {
    GLUE_INPUT, GLUE_OUTPUT, GLUE_PARAMETER, GLUE_CALCULATED_PARAMETER, GLUE_LOCAL
} GlueCausality;

/* One variable of the contract. */
typedef struct {
    const char *name;      /* structured FMI name, for messages */
    unsigned char type;    /* GlueType */
    unsigned char causality;
    unsigned char fixed;   /* a parameter settable before initialisation only */
} GlueVariable;

extern const GlueVariable glue_variables[GLUE_N_VARIABLES];

/* What the glue hands the model to report through: the FMI logger of the instance. */
typedef struct GlueInstance GlueInstance;
void glue_log(GlueInstance *inst, fmi2Status status, const char *format, ...);
/* Whether the instance is a model-exchange one (else co-simulation). */
int glue_is_model_exchange(const GlueInstance *inst);
/* The instance's scratch memory (glue_model_scratch_size() bytes). */
void *glue_scratch(GlueInstance *inst);
/* Value i of a setter's array of this type, as a double. */
double glue_value(const void *values, GlueType type, size_t i);

/* The model's data (defined by the model part, plain data). */
typedef struct GlueModel GlueModel;

size_t glue_model_size(void);
size_t glue_model_scratch_size(void);
/* Start values of every variable and the model's initial state. */
void glue_model_reset(GlueModel *m);
/* fmi2SetupExperiment's start time (finite, checked by the glue). */
void glue_model_start(GlueModel *m, double start_time);
/* Real, Integer and Boolean values as doubles (exact for the integers). */
double glue_model_get(const GlueModel *m, unsigned vr);
const char *glue_model_get_string(const GlueModel *m, unsigned vr);
#if GLUE_CHECKED_GET
/* Whether value v of vr (from glue_model_get) may be returned by fmi2GetReal, -Integer or
 * -Boolean: 0; or 1 with the reason in why, and the glue refuses the call (fmi2Error,
 * logged; the error state unless GLUE_ERROR_STATE is 0) without writing v. */
int glue_model_check_get(const GlueModel *m, unsigned vr, double v, char *why, size_t size);
#endif
/* Whether the model accepts these values (vr and settability already checked by the
 * glue; values read with glue_value): 0; or 1 with the reason in why, and the glue refuses
 * the call (the error state); or GLUE_REFUSED_BY_MODEL: the model logged the refusal and
 * remembers it, and the instance stays usable.  Refused, nothing of the call is set. */
#define GLUE_REFUSED_BY_MODEL 2
int glue_model_check_values(GlueModel *m, GlueInstance *inst,
                            const fmi2ValueReference vr[], size_t nvr, const void *values,
                            GlueType type, char *why, size_t size);
/* An input: stored as it is (doStep checks the sample). */
void glue_model_set_input(GlueModel *m, unsigned vr, double value);
/* A parameter (the glue checked that it may be set now); fmi2OK or fmi2Error, the
 * model logs why. */
fmi2Status glue_model_set_parameter(GlueModel *m, GlueInstance *inst, unsigned vr,
                                    double value);
/* The text every warning and error is also shown in (the error_message output). */
void glue_model_set_message(GlueModel *m, const char *text);
/* One communication step from t over h (the glue checked mode and continuity):
 * fmi2OK, fmi2Warning or fmi2Discard (sample refused, the model went on without it:
 * the step is taken) or fmi2Error (the step was refused; the model logged why). */
fmi2Status glue_model_do_step(GlueModel *m, GlueInstance *inst, double t, double h);
/* A doStep the glue refused (wrong mode, error state, discontinuity, step size): the
 * model counts it (rejected_samples). */
void glue_model_step_refused(GlueModel *m);
/* 0 if a restored state's data is one the model could have produced in this instance
 * (its type: glue_is_model_exchange), else 1 with the reason in why. */
int glue_model_check(const GlueModel *m, const GlueInstance *inst, char *why, size_t size);
/* Whether the model accepts step size h (0: it wrote the allowed ones into why). */
int glue_model_step_allowed(const GlueModel *m, double h, char *why, size_t size);
/* The instance entered the FMI error state (the model's outputs are no longer current). */
void glue_model_failed(GlueModel *m);
/* Whether the model can leave initialisation mode (0: why not, in why): a fixed
 * parameter whose value it refused can no longer be set after it. */
int glue_model_initialized(const GlueModel *m, char *why, size_t size);

#ifdef GLUE_MODEL_EXCHANGE
/* Model exchange (the glue checked mode and sizes; GLUE_N_STATES values each). */
void glue_model_set_time(GlueModel *m, double time);
void glue_model_get_states(const GlueModel *m, double *x);
/* 0 if the model takes the states x (then stored), else 1 with the reason in why. */
int glue_model_set_states(GlueModel *m, const double *x, char *why, size_t size);
/* The derivatives at the current time and states: 0, or 1 with the reason in why. */
int glue_model_derivatives(const GlueModel *m, double *dx, char *why, size_t size);
/* Event mode: the next time event (*defined = 0 if none ahead); the model may log. */
void glue_model_next_time_event(const GlueModel *m, GlueInstance *inst, int *defined,
                                double *time);
#endif

#ifdef GLUE_PROBE
/* Test builds only: GLUE_PROBE_N values of the last step that are no FMU variable
 * (exported as glue_probe(component, out)). */
#define GLUE_PROBE_N 3
void glue_model_probe(const GlueModel *m, double *out);
#endif

#endif /* FDF_FMI2_GLUE_H */
