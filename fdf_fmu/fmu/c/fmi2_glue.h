/*
 * fmi2_glue.h -- the contract between the generic FMI 2.0 co-simulation glue
 * (fmi2_glue.c) and one model (the Reference-FMUs split: a small model part over
 * shared glue).
 *
 * The glue knows the variables only through the table the generator writes from the
 * FMU's interface contract (glue_variables[]: name, type, causality, variability, in
 * value-reference order, value reference = index).  It implements the FMI 2.0
 * co-simulation state machine, value-reference and type checks, the refusal of
 * settings the contract forbids (outputs, calculated parameters, fixed parameters
 * after initialisation, anything after fmi2Terminate), the continuity of the
 * communication points, logging, the error state FMI 2.0 prescribes after fmi2Error,
 * and the FMU state (get/set/serialize, validated before use).  Everything else is
 * the model's (the functions below).
 *
 * The model's data is plain data without pointers (GlueModel, of glue_model_size()
 * bytes): an FMU state is a copy of it and its serialization is its bytes behind a
 * header naming the GUID, so a state is refused unless it comes from this very build
 * and the model's own check (glue_model_check) accepts every field.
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
 */
#if !defined(GLUE_GUID) || !defined(GLUE_N_VARIABLES) || !defined(GLUE_MESSAGE_SIZE)
#error "glue_config.h must define GLUE_GUID, GLUE_N_VARIABLES and GLUE_MESSAGE_SIZE"
#endif

typedef enum { GLUE_REAL, GLUE_INTEGER, GLUE_BOOLEAN, GLUE_STRING } GlueType;
typedef enum {
    GLUE_INPUT, GLUE_OUTPUT, GLUE_PARAMETER, GLUE_CALCULATED_PARAMETER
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

/* The model's data (defined by the model part, plain data). */
typedef struct GlueModel GlueModel;

size_t glue_model_size(void);
/* Start values of every variable and the model's initial state. */
void glue_model_reset(GlueModel *m);
/* fmi2SetupExperiment's start time (finite, checked by the glue). */
void glue_model_start(GlueModel *m, double start_time);
/* Real, Integer and Boolean values as doubles (exact for the integers). */
double glue_model_get(const GlueModel *m, unsigned vr);
const char *glue_model_get_string(const GlueModel *m, unsigned vr);
/* An input: stored as it is (doStep checks the sample). */
void glue_model_set_input(GlueModel *m, unsigned vr, double value);
/* A parameter (the glue checked that it may be set now); fmi2OK or fmi2Error, the
 * model logs why. */
fmi2Status glue_model_set_parameter(GlueModel *m, GlueInstance *inst, unsigned vr,
                                    double value);
/* The text every warning and error is also shown in (the error_message output). */
void glue_model_set_message(GlueModel *m, const char *text);
/* One communication step from t over h (the glue checked mode and continuity):
 * fmi2OK, fmi2Discard (sample refused, the model went on without it) or fmi2Error
 * (the step was refused; the model logged why). */
fmi2Status glue_model_do_step(GlueModel *m, GlueInstance *inst, double t, double h);
/* A doStep the glue refused (wrong mode, error state, discontinuity, step size): the
 * model counts it (rejected_samples). */
void glue_model_step_refused(GlueModel *m);
/* 0 if a restored state's data is one the model could have produced, else 1 with the
 * reason in why. */
int glue_model_check(const GlueModel *m, char *why, size_t size);
/* Whether the model accepts step size h (0: it wrote the allowed ones into why). */
int glue_model_step_allowed(const GlueModel *m, double h, char *why, size_t size);

#ifdef GLUE_PROBE
/* Test builds only: GLUE_PROBE_N values of the last step that are no FMU variable
 * (exported as glue_probe(component, out)). */
#define GLUE_PROBE_N 3
void glue_model_probe(const GlueModel *m, double *out);
#endif

#endif /* FDF_FMI2_GLUE_H */
