/*
 * fmi2_glue.c -- generic FMI 2.0 glue over one model (fmi2_glue.h): co-simulation, and
 * model exchange too when glue_config.h defines GLUE_MODEL_EXCHANGE.
 *
 * Nothing here is model specific: the variables come from glue_variables[] (generated
 * from the interface contract), the GUID and identifier from glue_config.h, the
 * behaviour from the glue_model_* functions.
 *
 * Errors: every refused call returns fmi2Error, is passed to the logger callback
 * (category logStatusError) whatever loggingOn says (FMI 2.0: loggingOn controls
 * debug messages, an error is always reported), changes nothing, and (GLUE_ERROR_STATE)
 * puts the instance in the error state FMI 2.0 prescribes after fmi2Error: every later
 * fmi2DoStep is refused, naming the first failure, until fmi2SetFMUstate restores a
 * state or fmi2Reset starts over.  The FMU never aborts the host.
 */

#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2_glue.h"

/* FMI 2.0 states (standard, sections 4.2.4 co-simulation, 3.2.3 model exchange), as
 * bits so that a call names the set of states it is allowed in. */
enum { MODE_INSTANTIATED = 1, MODE_INITIALIZATION = 2, MODE_STEP_COMPLETE = 4,
       MODE_TERMINATED = 8, MODE_EVENT = 16, MODE_CONTINUOUS = 32 };

/* What the glue keeps of the simulation: plain data, part of every FMU state. */
typedef struct {
    int mode;
    int has_next;          /* next_time is defined (after initialisation) */
    double next_time;      /* the communication point the next doStep must start at */
    char failure[GLUE_MESSAGE_SIZE]; /* the first refused call: the error state */
} GlueState;

/* The log categories every glue FMU declares (fdf_fmu/fmu/interface.py
 * GLUE_LOG_CATEGORIES), one per status a message is logged with; fmi2Error messages are
 * always logged, whatever fmi2SetDebugLogging says. */
enum { CATEGORY_EVENTS, CATEGORY_WARNING, CATEGORY_DISCARD, CATEGORY_ERROR, N_CATEGORIES };
static const char *const category_names[N_CATEGORIES] = {
    "logEvents", "logStatusWarning", "logStatusDiscard", "logStatusError"};

struct GlueInstance {
    GlueState s;
    GlueModel *model;
    void *scratch;             /* the model's, no part of a state */
    fmi2Type type;
    char name[256];
    fmi2CallbackFunctions cb;  /* a copy: the host's struct need not outlive the call */
    int category_on[N_CATEGORIES];
    char last_message[GLUE_MESSAGE_SIZE]; /* the last warning or error logged */
};

#define STATE_MAGIC 0x46444653u /* "FDFS" */
#define STATE_VERSION 2u
typedef struct {
    unsigned magic, version;
    unsigned long long size;   /* bytes after the header */
    unsigned long long digest; /* FNV-1a of those bytes: a damaged copy is refused */
    char guid[64];
} StateHeader;

/* FNV-1a, 64 bits: not cryptographic, it detects a damaged or edited copy (a state that
 * passed every range check could still steer the diagnosis wrongly). */
static unsigned long long state_digest(const unsigned char *bytes, size_t n)
{
    unsigned long long d = 14695981039346656037ull;
    size_t i;
    for (i = 0; i < n; i++) {
        d ^= bytes[i];
        d *= 1099511628211ull;
    }
    return d;
}

/* ------------------------------------------------------------------ logging */

/* The logger's message is a printf format that many importers print as it is, others
 * expand: the text itself, every % doubled, reads the same either way. */
static void escape_percent(const char *text, char *out, size_t size)
{
    size_t i, j = 0;
    for (i = 0; text[i] != '\0' && j + 2 < size; i++) {
        if (text[i] == '%')
            out[j++] = '%';
        out[j++] = text[i];
    }
    out[j] = '\0';
}

static void vlog(GlueInstance *inst, fmi2Status status, const char *format, va_list ap)
{
    char text[GLUE_MESSAGE_SIZE];
    int category = status >= fmi2Error ? CATEGORY_ERROR : status == fmi2Warning ? CATEGORY_WARNING
                 : status == fmi2Discard ? CATEGORY_DISCARD : CATEGORY_EVENTS;
    vsnprintf(text, sizeof text, format, ap);
    if (status >= fmi2Warning) {
        glue_model_set_message(inst->model, text);
        snprintf(inst->last_message, sizeof inst->last_message, "%s", text);
    }
    if (inst->cb.logger == NULL || !(category == CATEGORY_ERROR || inst->category_on[category]))
        return;
    {
        char escaped[2 * GLUE_MESSAGE_SIZE];
        escape_percent(text, escaped, sizeof escaped);
        inst->cb.logger(inst->cb.componentEnvironment, inst->name, status,
                        category_names[category], escaped);
    }
}

/* An error before there is an instance to log through. */
static void early_error(const fmi2CallbackFunctions *functions, const char *name,
                        const char *format, ...)
{
    char text[GLUE_MESSAGE_SIZE], escaped[2 * GLUE_MESSAGE_SIZE];
    va_list ap;
    if (functions->logger == NULL)
        return;
    va_start(ap, format);
    vsnprintf(text, sizeof text, format, ap);
    va_end(ap);
    escape_percent(text, escaped, sizeof escaped);
    functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                      escaped);
}

void glue_log(GlueInstance *inst, fmi2Status status, const char *format, ...)
{
    va_list ap;
    va_start(ap, format);
    vlog(inst, status, format, ap);
    va_end(ap);
}

/* The FMI error state (GLUE_ERROR_STATE), its first failure named; the model hears of
 * it (its outputs are no longer current). */
static void enter_error_state(GlueInstance *inst, const char *failure)
{
    if (!GLUE_ERROR_STATE || failure[0] == '\0')
        return;
    if (inst->s.failure[0] == '\0')
        snprintf(inst->s.failure, sizeof inst->s.failure, "%s", failure);
    glue_model_failed(inst->model);
}

/* Log a refused call, enter the error state, return fmi2Error. */
static fmi2Status refuse(GlueInstance *inst, const char *format, ...)
{
    char text[GLUE_MESSAGE_SIZE];
    va_list ap;
    va_start(ap, format);
    vsnprintf(text, sizeof text, format, ap);
    va_end(ap);
    glue_log(inst, fmi2Error, "%s", text);
    enter_error_state(inst, text);
    return fmi2Error;
}

static const char *mode_name(int mode)
{
    switch (mode) {
    case MODE_INSTANTIATED: return "instantiated";
    case MODE_INITIALIZATION: return "initializationMode";
    case MODE_STEP_COMPLETE: return "stepComplete";
    case MODE_TERMINATED: return "terminated";
    case MODE_EVENT: return "eventMode";
    case MODE_CONTINUOUS: return "continuousTimeMode";
    default: return "unknown";
    }
}

/* The states of a set, as "a, b or c". */
static const char *mode_list(int allowed, char *text, size_t size)
{
    int bit, left = allowed;
    size_t used = 0;
    text[0] = '\0';
    for (bit = MODE_INSTANTIATED; bit <= MODE_CONTINUOUS && used < size; bit <<= 1) {
        if (!(allowed & bit))
            continue;
        left &= ~bit;
        used += (size_t)snprintf(text + used, size - used, "%s%s",
                                 used == 0 ? "" : left ? ", " : " or ", mode_name(bit));
    }
    return text;
}

/* The instance if it may make this call now, else NULL (refused and logged). */
static GlueInstance *allowed(fmi2Component c, const char *call, int modes)
{
    GlueInstance *inst = (GlueInstance *)c;
    char list[128];
    if (inst == NULL)
        return NULL;
    if (!(inst->s.mode & modes)) {
        refuse(inst, "%s is not allowed in state %s (FMI 2.0 allows it in %s); ignored", call,
               mode_name(inst->s.mode), mode_list(modes, list, sizeof list));
        return NULL;
    }
    return inst;
}

/* A transition of the state machine, once allowed() (or me_allowed()) let the call in. */
static fmi2Status enter_mode(GlueInstance *inst, int mode)
{
    if (inst == NULL)
        return fmi2Error;
    inst->s.mode = mode;
    return fmi2OK;
}

#ifdef GLUE_MODEL_EXCHANGE
#define ME_MODES (MODE_EVENT | MODE_CONTINUOUS)
#else
#define ME_MODES 0
#endif
#define ANY_MODE (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_STEP_COMPLETE | \
                  MODE_TERMINATED | ME_MODES)

int glue_is_model_exchange(const GlueInstance *inst) { return inst->type == fmi2ModelExchange; }
void *glue_scratch(GlueInstance *inst) { return inst->scratch; }

double glue_value(const void *values, GlueType type, size_t i)
{
    return type == GLUE_REAL ? ((const fmi2Real *)values)[i]
         : type == GLUE_INTEGER ? (double)((const fmi2Integer *)values)[i]
         : (double)(((const fmi2Boolean *)values)[i] != fmi2False);
}

/* ------------------------------------------------------------ life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    GlueInstance *inst = allowed(c, "fmi2SetDebugLogging", ANY_MODE);
    int on[N_CATEGORIES], k;
    size_t i;
    if (inst == NULL)
        return fmi2Error;
    if (nCategories > 0 && categories == NULL)
        return refuse(inst, "fmi2SetDebugLogging: %zu categories but no array", nCategories);
    /* FMI 2.0 (2.1.5): off, no messages; on, all of them, or only the listed categories */
    for (k = 0; k < N_CATEGORIES; k++)
        on[k] = loggingOn != fmi2False && nCategories == 0;
    for (i = 0; i < nCategories; i++) {
        for (k = 0; k < N_CATEGORIES; k++)
            if (categories[i] != NULL && strcmp(categories[i], category_names[k]) == 0)
                break;
        if (k == N_CATEGORIES) {
            char known[128];
            size_t used = 0;
            for (k = 0; k < N_CATEGORIES; k++)
                used += (size_t)snprintf(known + used, sizeof known - used, "%s%s",
                                         k ? ", " : "", category_names[k]);
            return refuse(inst, "fmi2SetDebugLogging: categories[%zu] is %s%.64s%s, not one of "
                          "%s; logging unchanged", i, categories[i] ? "'" : "",
                          categories[i] ? categories[i] : "NULL", categories[i] ? "'" : "",
                          known);
        }
        on[k] = loggingOn != fmi2False;
    }
    memcpy(inst->category_on, on, sizeof on);
    return fmi2OK;
}

static void start_over(GlueInstance *inst)
{
    memset(&inst->s, 0, sizeof inst->s);
    inst->s.mode = MODE_INSTANTIATED;
    glue_model_reset(inst->model);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible,
                              fmi2Boolean loggingOn)
{
    GlueInstance *inst;
    const char *name = instanceName ? instanceName : "";
    (void)fmuResourceLocation;
    (void)visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL)
        return NULL; /* nothing to allocate with, nor (maybe) to log through */
#define EARLY_ERROR(...) do { early_error(functions, name, __VA_ARGS__); return NULL; } while (0)
#ifdef GLUE_MODEL_EXCHANGE
    if (fmuType != fmi2CoSimulation && fmuType != fmi2ModelExchange)
        EARLY_ERROR("fmi2Instantiate: unknown FMU type %d", (int)fmuType);
#else
    if (fmuType != fmi2CoSimulation)
        EARLY_ERROR("fmi2Instantiate: %s is a co-simulation FMU only", GLUE_MODEL_IDENTIFIER);
#endif
    if (name[0] == '\0')  /* FMI 2.0: the instance name is not empty */
        EARLY_ERROR("fmi2Instantiate: the instance name must not be empty");
    if (fmuGUID == NULL || strcmp(fmuGUID, GLUE_GUID) != 0)
        EARLY_ERROR("fmi2Instantiate: GUID %s does not match this binary's %s",
                    fmuGUID ? fmuGUID : "(null)", GLUE_GUID);
    inst = (GlueInstance *)functions->allocateMemory(1, sizeof *inst);
    if (inst == NULL)
        EARLY_ERROR("fmi2Instantiate: out of memory");
    memset(inst, 0, sizeof *inst);
    inst->model = (GlueModel *)functions->allocateMemory(1, glue_model_size());
    /* zeroed here: allocateMemory is calloc-like by the standard, not by every host */
    inst->scratch = functions->allocateMemory(1, glue_model_scratch_size() + 1);
    if (inst->model == NULL || inst->scratch == NULL) {
        if (inst->model != NULL)
            functions->freeMemory(inst->model);
        if (inst->scratch != NULL)
            functions->freeMemory(inst->scratch);
        functions->freeMemory(inst);
        EARLY_ERROR("fmi2Instantiate: out of memory");
    }
#undef EARLY_ERROR
    memset(inst->scratch, 0, glue_model_scratch_size() + 1);
    inst->type = fmuType;
    inst->cb = *functions;
    /* warnings and discards name what was refused: logged unless switched off by
     * fmi2SetDebugLogging; fmi2OK messages only with loggingOn */
    inst->category_on[CATEGORY_EVENTS] = loggingOn != fmi2False;
    inst->category_on[CATEGORY_WARNING] = inst->category_on[CATEGORY_DISCARD] = 1;
    snprintf(inst->name, sizeof inst->name, "%s", name);
    start_over(inst);
    return inst;
}

void fmi2FreeInstance(fmi2Component c)
{
    GlueInstance *inst = (GlueInstance *)c;
    if (inst == NULL)
        return;
    inst->cb.freeMemory(inst->model);
    inst->cb.freeMemory(inst->scratch);
    inst->cb.freeMemory(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    GlueInstance *inst = allowed(c, "fmi2SetupExperiment", MODE_INSTANTIATED);
    (void)toleranceDefined; (void)tolerance;
    if (inst == NULL)
        return fmi2Error;
    if (!isfinite(startTime))
        return refuse(inst, "fmi2SetupExperiment: startTime %.17g is not finite; ignored",
                      startTime);
    if (stopTimeDefined && !(stopTime >= startTime))
        return refuse(inst, "fmi2SetupExperiment: stopTime %.17g is before startTime %.17g; "
                      "ignored", stopTime, startTime);
    glue_model_start(inst->model, startTime);
    inst->s.next_time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    return enter_mode(allowed(c, "fmi2EnterInitializationMode", MODE_INSTANTIATED), MODE_INITIALIZATION);
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    GlueInstance *inst = allowed(c, "fmi2ExitInitializationMode", MODE_INITIALIZATION);
    char why[GLUE_MESSAGE_SIZE];
    if (inst == NULL)
        return fmi2Error;
    why[0] = '\0';
    if (!glue_model_initialized(inst->model, why, sizeof why))
        return refuse(inst, "fmi2ExitInitializationMode refused: %s", why);
    inst->s.mode = inst->type == fmi2ModelExchange ? MODE_EVENT : MODE_STEP_COMPLETE;
    inst->s.has_next = 1;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    return enter_mode(allowed(c, "fmi2Terminate", MODE_STEP_COMPLETE | ME_MODES), MODE_TERMINATED);
}

fmi2Status fmi2Reset(fmi2Component c)
{
    GlueInstance *inst = allowed(c, "fmi2Reset", ANY_MODE);
    if (inst == NULL)
        return fmi2Error;
    start_over(inst);
    return fmi2OK;
}

/* -------------------------------------------------------------- variables */

/* Why vr is not a variable of this type ("" if it is). */
static int bad_reference(GlueInstance *inst, const char *call, fmi2ValueReference vr,
                         GlueType type)
{
    static const char *const names[] = {"Real", "Integer", "Boolean", "String"};
    if (vr >= GLUE_N_VARIABLES) {
        refuse(inst, "%s: unknown value reference %u (this FMU has 0..%d)", call, (unsigned)vr,
               GLUE_N_VARIABLES - 1);
        return 1;
    }
    if (glue_variables[vr].type != type) {
        refuse(inst, "%s: value reference %u (%s) is a %s, not a %s", call, (unsigned)vr,
               glue_variables[vr].name, names[glue_variables[vr].type], names[type]);
        return 1;
    }
    return 0;
}

static int bad_arrays(GlueInstance *inst, const char *call, const void *vr, size_t nvr,
                      const void *values)
{
    if (nvr > 0 && (vr == NULL || values == NULL)) {
        refuse(inst, "%s: %zu value references but a NULL array", call, nvr);
        return 1;
    }
    return 0;
}

#define GET_MODES ((GLUE_GET_WHEN_INSTANTIATED ? MODE_INSTANTIATED : 0) | MODE_INITIALIZATION | \
                   MODE_STEP_COMPLETE | MODE_TERMINATED | ME_MODES)

static fmi2Status get_numbers(fmi2Component c, const char *call, const fmi2ValueReference vr[],
                              size_t nvr, GlueType type, void *values)
{
    GlueInstance *inst = allowed(c, call, GET_MODES);
    size_t i;
    if (inst == NULL || bad_arrays(inst, call, vr, nvr, values))
        return fmi2Error;
    for (i = 0; i < nvr; i++)
        if (bad_reference(inst, call, vr[i], type))
            return fmi2Error;
    for (i = 0; i < nvr; i++) {
        double v = glue_model_get(inst->model, vr[i]);
#if GLUE_CHECKED_GET
        char why[GLUE_MESSAGE_SIZE];
        if (glue_model_check_get(inst->model, vr[i], v, why, sizeof why))
            return refuse(inst, "%s: %s", call, why);
#endif
        if (type == GLUE_REAL)
            ((fmi2Real *)values)[i] = v;
        else if (type == GLUE_INTEGER)
            ((fmi2Integer *)values)[i] = (fmi2Integer)v;
        else
            ((fmi2Boolean *)values)[i] = v != 0.0 ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    return get_numbers(c, "fmi2GetReal", vr, nvr, GLUE_REAL, value);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Integer value[])
{
    return get_numbers(c, "fmi2GetInteger", vr, nvr, GLUE_INTEGER, value);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          fmi2Boolean value[])
{
    return get_numbers(c, "fmi2GetBoolean", vr, nvr, GLUE_BOOLEAN, value);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         fmi2String value[])
{
    GlueInstance *inst = allowed(c, "fmi2GetString", GET_MODES);
    size_t i;
    if (inst == NULL || bad_arrays(inst, "fmi2GetString", vr, nvr, value))
        return fmi2Error;
    for (i = 0; i < nvr; i++)
        if (bad_reference(inst, "fmi2GetString", vr[i], GLUE_STRING))
            return fmi2Error;
    for (i = 0; i < nvr; i++)
        value[i] = glue_model_get_string(inst->model, vr[i]);
    return fmi2OK;
}

/* Whether variable vr may be set now (refused and logged if not). */
static int settable(GlueInstance *inst, const char *call, fmi2ValueReference vr)
{
    const GlueVariable *v = &glue_variables[vr];
    if (inst->s.mode == MODE_TERMINATED) {
        refuse(inst, "%s: %s cannot be set after fmi2Terminate; ignored", call, v->name);
        return 0;
    }
    if (v->causality == GLUE_INPUT)
        return 1;
    if (v->causality != GLUE_PARAMETER) {
        refuse(inst, "%s: variable %s (%s) cannot be set; ignored", call, v->name,
               v->causality == GLUE_OUTPUT ? "output" : v->causality == GLUE_LOCAL ? "local"
               : "calculatedParameter");
        return 0;
    }
    if (v->fixed && !(inst->s.mode & (MODE_INSTANTIATED | MODE_INITIALIZATION))) {
        refuse(inst, "%s: parameter %s is fixed and cannot be changed after initialisation; "
               "ignored", call, v->name);
        return 0;
    }
    if (!v->fixed && inst->s.mode == MODE_CONTINUOUS) {
        refuse(inst, "%s: parameter %s is tunable and can be changed in eventMode only, not in "
               "continuousTimeMode; ignored", call, v->name);
        return 0;
    }
    return 1;
}

static fmi2Status set_numbers(fmi2Component c, const char *call, const fmi2ValueReference vr[],
                              size_t nvr, GlueType type, const void *values)
{
    GlueInstance *inst = allowed(c, call, ANY_MODE);
    fmi2Status status = fmi2OK;
    char why[GLUE_MESSAGE_SIZE];
    size_t i;
    if (inst == NULL || bad_arrays(inst, call, vr, nvr, values))
        return fmi2Error;
    for (i = 0; i < nvr; i++)  /* every reference checked first: a refused call sets nothing */
        if (bad_reference(inst, call, vr[i], type) || !settable(inst, call, vr[i]))
            return fmi2Error;
    if (nvr > 0) {
        int refused = glue_model_check_values(inst->model, inst, vr, nvr, values, type, why,
                                              sizeof why);
        if (refused == GLUE_REFUSED_BY_MODEL)  /* logged; the model keeps the instance usable */
            return fmi2Error;
        if (refused)
            return refuse(inst, "%s: %s", call, why);
    }
    for (i = 0; i < nvr; i++) {
        double v = glue_value(values, type, i);
        if (glue_variables[vr[i]].causality == GLUE_INPUT)
            glue_model_set_input(inst->model, vr[i], v);
        else if (glue_model_set_parameter(inst->model, inst, vr[i], v) != fmi2OK)
            status = fmi2Error;
    }
    return status;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                       const fmi2Real value[])
{
    return set_numbers(c, "fmi2SetReal", vr, nvr, GLUE_REAL, value);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Integer value[])
{
    return set_numbers(c, "fmi2SetInteger", vr, nvr, GLUE_INTEGER, value);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                          const fmi2Boolean value[])
{
    return set_numbers(c, "fmi2SetBoolean", vr, nvr, GLUE_BOOLEAN, value);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                         const fmi2String value[])
{
    GlueInstance *inst = allowed(c, "fmi2SetString", ANY_MODE);
    size_t i;
    if (inst == NULL || bad_arrays(inst, "fmi2SetString", vr, nvr, value))
        return fmi2Error;
    for (i = 0; i < nvr; i++)
        if (bad_reference(inst, "fmi2SetString", vr[i], GLUE_STRING) ||
            !settable(inst, "fmi2SetString", vr[i]))
            return fmi2Error;
    return nvr ? refuse(inst, "fmi2SetString: this FMU has no settable String") : fmi2OK;
}

/* ------------------------------------------------------------- FMU state */

static size_t state_size(void) { return sizeof(GlueState) + glue_model_size(); }
/* A state in memory and serialised alike: the header, then the state (the header's
 * digest is filled in when serialised; in memory the header tells another FMU's state). */
static size_t stored_size(void) { return sizeof(StateHeader) + state_size(); }

static void write_header(unsigned char *to)
{
    StateHeader h;
    memset(&h, 0, sizeof h);
    h.magic = STATE_MAGIC;
    h.version = STATE_VERSION;
    h.size = state_size();
    snprintf(h.guid, sizeof h.guid, "%s", GLUE_GUID);
    memcpy(to, &h, sizeof h);
}

/* Why a header is not one of this build's states ("" if it is). */
static void header_problem(const StateHeader *h, char *why, size_t size)
{
    why[0] = '\0';
    if (h->magic != STATE_MAGIC || h->version != STATE_VERSION || h->size != state_size())
        snprintf(why, size, "not a state of this FMU version (bad header)");
    else if (memchr(h->guid, '\0', sizeof h->guid) == NULL || strcmp(h->guid, GLUE_GUID) != 0)
        snprintf(why, size, "the state comes from another build (GUID is not %s)", GLUE_GUID);
}

static void save(const GlueInstance *inst, unsigned char *to)
{
    memcpy(to, &inst->s, sizeof inst->s);
    memcpy(to + sizeof inst->s, inst->model, glue_model_size());
}

/* Whether mode is one state of the instance's state machine. */
static int mode_of(const GlueInstance *inst, int mode)
{
    int own = inst->type == fmi2ModelExchange ? ME_MODES : MODE_STEP_COMPLETE;
    return (mode & (MODE_INSTANTIATED | MODE_INITIALIZATION | MODE_TERMINATED | own)) != 0 &&
           (mode & (mode - 1)) == 0;
}

/* Restore from bytes after every field was checked (nothing changes if refused). */
static fmi2Status restore(GlueInstance *inst, const char *call, const unsigned char *from)
{
    char why[GLUE_MESSAGE_SIZE];
    GlueState s;
    GlueModel *probe = (GlueModel *)inst->cb.allocateMemory(1, glue_model_size());
    int bad;
    if (probe == NULL)
        return refuse(inst, "%s: out of memory", call);
    memcpy(&s, from, sizeof s);
    memcpy(probe, from + sizeof s, glue_model_size());
    why[0] = '\0';
    if (!mode_of(inst, s.mode))
        snprintf(why, sizeof why, "mode %d is not an FMI state of this instance", s.mode);
    else if ((s.has_next != 0 && s.has_next != 1) || !isfinite(s.next_time))
        snprintf(why, sizeof why, "the next communication point is not a finite time");
    else if (memchr(s.failure, '\0', sizeof s.failure) == NULL)
        snprintf(why, sizeof why, "the failure message is not terminated");
    else if (!GLUE_ERROR_STATE && s.failure[0] != '\0')
        snprintf(why, sizeof why, "this FMU has no error state to restore");
    bad = why[0] != '\0' || glue_model_check(probe, inst, why, sizeof why);
    if (!bad) {
        inst->s = s;
        memcpy(inst->model, probe, glue_model_size());
    }
    inst->cb.freeMemory(probe);
    return bad ? refuse(inst, "%s refused: %s", call, why) : fmi2OK;
}

/* Whether a state the host hands back for reuse (fmi2GetFMUstate, fmi2DeSerializeFMUstate)
 * is one of this build's, by its header: another FMU's state, or this one's of another
 * build, is not written into (it may be smaller); a new one is allocated instead.  The
 * header is read: FMI 2.0 allows only a state an FMU returned here, so at least that. */
static int own_state(const void *state)
{
    StateHeader h;
    char why[GLUE_MESSAGE_SIZE];
    if (state == NULL)
        return 0;
    memcpy(&h, state, sizeof h);
    header_problem(&h, why, sizeof why);
    return why[0] == '\0';
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    GlueInstance *inst = allowed(c, "fmi2GetFMUstate", ANY_MODE);
    unsigned char *copy;
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL)
        return refuse(inst, "fmi2GetFMUstate: NULL state pointer");
    copy = (unsigned char *)(own_state(*FMUstate) ? *FMUstate
                             : inst->cb.allocateMemory(1, stored_size()));
    if (copy == NULL)
        return refuse(inst, "fmi2GetFMUstate: out of memory");
    write_header(copy);
    save(inst, copy + sizeof(StateHeader));
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    GlueInstance *inst = allowed(c, "fmi2SetFMUstate", ANY_MODE);
    StateHeader h;
    char why[GLUE_MESSAGE_SIZE];
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL)
        return refuse(inst, "fmi2SetFMUstate: NULL state");
    memcpy(&h, FMUstate, sizeof h);
    header_problem(&h, why, sizeof why);
    if (why[0] != '\0')
        return refuse(inst, "fmi2SetFMUstate refused: %s", why);
    return restore(inst, "fmi2SetFMUstate", (const unsigned char *)FMUstate + sizeof h);
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    GlueInstance *inst = allowed(c, "fmi2FreeFMUstate", ANY_MODE);
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate != NULL && *FMUstate != NULL) {
        inst->cb.freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    GlueInstance *inst = allowed(c, "fmi2SerializedFMUstateSize", ANY_MODE);
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL || size == NULL)
        return refuse(inst, "fmi2SerializedFMUstateSize: NULL argument");
    *size = stored_size();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte bytes[],
                                 size_t size)
{
    GlueInstance *inst = allowed(c, "fmi2SerializeFMUstate", ANY_MODE);
    StateHeader h;
    char why[GLUE_MESSAGE_SIZE];
    if (inst == NULL)
        return fmi2Error;
    if (FMUstate == NULL || bytes == NULL)
        return refuse(inst, "fmi2SerializeFMUstate: NULL argument");
    if (size < stored_size())
        return refuse(inst, "fmi2SerializeFMUstate: %zu bytes given, %zu needed", size,
                      stored_size());
    memcpy(&h, FMUstate, sizeof h);
    header_problem(&h, why, sizeof why);
    if (why[0] != '\0')
        return refuse(inst, "fmi2SerializeFMUstate refused: %s", why);
    h.digest = state_digest((const unsigned char *)FMUstate + sizeof h, state_size());
    memcpy(bytes, &h, sizeof h);
    memcpy(bytes + sizeof h, (const unsigned char *)FMUstate + sizeof h, state_size());
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    GlueInstance *inst = allowed(c, "fmi2DeSerializeFMUstate", ANY_MODE);
    StateHeader h;
    GlueInstance probe;
    char why[GLUE_MESSAGE_SIZE];
    unsigned char *copy;
    if (inst == NULL)
        return fmi2Error;
    if (bytes == NULL || FMUstate == NULL)
        return refuse(inst, "fmi2DeSerializeFMUstate: NULL argument");
    if (size != stored_size())
        return refuse(inst, "fmi2DeSerializeFMUstate refused: %zu bytes, a state of this FMU "
                      "has %zu", size, stored_size());
    memcpy(&h, bytes, sizeof h);
    header_problem(&h, why, sizeof why);
    if (why[0] != '\0')
        return refuse(inst, "fmi2DeSerializeFMUstate refused: %s", why);
    if (h.digest != state_digest((const unsigned char *)bytes + sizeof h, state_size()))
        return refuse(inst, "fmi2DeSerializeFMUstate refused: the bytes differ from the "
                      "state that was serialised (digest mismatch: damaged or edited)");
    /* checked now, on a probe instance, so a bad state is refused here, not at SetFMUstate */
    probe = *inst;
    probe.model = (GlueModel *)inst->cb.allocateMemory(1, glue_model_size());
    if (probe.model == NULL)
        return refuse(inst, "fmi2DeSerializeFMUstate: out of memory");
    memcpy(probe.model, inst->model, glue_model_size());
    if (restore(&probe, "fmi2DeSerializeFMUstate", (const unsigned char *)bytes + sizeof h)
            != fmi2OK) {
        inst->cb.freeMemory(probe.model);
        /* the probe logged why; the instance carries it (error_message, error state) */
        glue_model_set_message(inst->model, probe.last_message);
        snprintf(inst->last_message, sizeof inst->last_message, "%s", probe.last_message);
        enter_error_state(inst, probe.s.failure);
        return fmi2Error;
    }
    inst->cb.freeMemory(probe.model);
    /* into a state of this build handed back for reuse (as fmpy offers), else a new copy:
     * what else *FMUstate held is not written through (another FMU's smaller state) */
    copy = (unsigned char *)(own_state(*FMUstate) ? *FMUstate
                             : inst->cb.allocateMemory(1, stored_size()));
    if (copy == NULL)
        return refuse(inst, "fmi2DeSerializeFMUstate: out of memory");
    memcpy(copy, bytes, stored_size());
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[],
                                        size_t nUnknown, const fmi2ValueReference vKnown_ref[],
                                        size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[])
{
    GlueInstance *inst = (GlueInstance *)c;
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown;
    (void)dvUnknown;
    return inst ? refuse(inst, "fmi2GetDirectionalDerivative is not provided "
                         "(providesDirectionalDerivative is false)") : fmi2Error;
}

/* --------------------------------------------------------- co-simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    GlueInstance *inst = (GlueInstance *)c;
    (void)vr; (void)nvr; (void)order; (void)value;
    return inst ? refuse(inst, "fmi2SetRealInputDerivatives: canInterpolateInputs is false")
                : fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[],
                                        size_t nvr, const fmi2Integer order[], fmi2Real value[])
{
    GlueInstance *inst = (GlueInstance *)c;
    (void)vr; (void)nvr; (void)order; (void)value;
    return inst ? refuse(inst, "fmi2GetRealOutputDerivatives: maxOutputDerivativeOrder is 0")
                : fmi2Error;
}

/* How far a communication point may be from the last one plus its step: the round-off of
 * a master that computes t0 + k h instead of adding h (a few ulps of t), and a millionth
 * of the step; never a fraction of t, which at a rig's clock time (1.7e9 s) is steps. */
static double continuity_tolerance(double expected, double h)
{
    return 16.0 * DBL_EPSILON * fabs(expected) + 1e-6 * fabs(h);
}

/* The glue's reasons to refuse this doStep ("" if none). */
static void step_problem(GlueInstance *inst, double t, double h, char *why, size_t size)
{
    double expected = inst->s.next_time;
    why[0] = '\0';
    if (inst->s.mode != MODE_STEP_COMPLETE)
        snprintf(why, size, "doStep is not allowed in state %s (only after "
                 "fmi2ExitInitializationMode and before fmi2Terminate)", mode_name(inst->s.mode));
    else if (inst->s.failure[0] != '\0')
        snprintf(why, size, "the instance is in the error state since: %s (restore a state "
                 "with fmi2SetFMUstate, or fmi2Reset)", inst->s.failure);
    else if (!isfinite(t) || !isfinite(h))
        snprintf(why, size, "the communication point and step must be finite");
    else if (fabs(t - expected) > continuity_tolerance(expected, h))
        snprintf(why, size, "the communication point must continue from the last step at "
                 "t = %.17g (or restore a state with fmi2SetFMUstate first)", expected);
    else
        glue_model_step_allowed(inst->model, h, why, size);
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint,
                      fmi2Real communicationStepSize, fmi2Boolean noSetFMUStatePriorToCurrentPoint)
{
    GlueInstance *inst = (GlueInstance *)c;
    char why[GLUE_MESSAGE_SIZE];
    fmi2Status status;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (inst == NULL)
        return fmi2Error;
    step_problem(inst, currentCommunicationPoint, communicationStepSize, why, sizeof why);
    if (why[0] != '\0') {
        glue_model_step_refused(inst->model);
        return refuse(inst, "doStep(t = %.17g, h = %.17g) refused: %s",
                      currentCommunicationPoint, communicationStepSize, why);
    }
    status = glue_model_do_step(inst->model, inst, currentCommunicationPoint,
                                communicationStepSize);
    if (status == fmi2Error) {
        enter_error_state(inst, inst->last_message);
        return fmi2Error;
    }
    inst->s.next_time = currentCommunicationPoint + communicationStepSize;
    return status;
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    GlueInstance *inst = (GlueInstance *)c;
    return inst ? refuse(inst, "fmi2CancelStep: doStep never returns fmi2Pending") : fmi2Error;
}

/* A status this FMU does not have (doStep is synchronous: never fmi2Pending): fmi2Discard,
 * as the standard lets a master ask after a discarded step, and no error state. */
static fmi2Status no_status(fmi2Component c, const char *call, fmi2StatusKind s)
{
    GlueInstance *inst = (GlueInstance *)c;
    if (inst == NULL)
        return fmi2Error;
    glue_log(inst, fmi2Discard, "%s: status kind %d is not provided (doStep is synchronous "
             "and never returns fmi2Pending)", call, (int)s);
    return fmi2Discard;
}

/* The instance if a status query of it can be answered (a NULL value is refused). */
static GlueInstance *status_query(fmi2Component c, const char *call, const void *value)
{
    GlueInstance *inst = (GlueInstance *)c;
    if (inst != NULL && value == NULL) {
        refuse(inst, "%s: NULL value pointer", call);
        return NULL;
    }
    return inst;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    if (status_query(c, "fmi2GetStatus", value) == NULL)
        return fmi2Error;
    return no_status(c, "fmi2GetStatus", s);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    GlueInstance *inst = status_query(c, "fmi2GetRealStatus", value);
    if (inst == NULL)
        return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = inst->s.next_time;
        return fmi2OK;
    }
    return no_status(c, "fmi2GetRealStatus", s);
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    if (status_query(c, "fmi2GetIntegerStatus", value) == NULL)
        return fmi2Error;
    return no_status(c, "fmi2GetIntegerStatus", s);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    GlueInstance *inst = status_query(c, "fmi2GetBooleanStatus", value);
    if (inst == NULL)
        return fmi2Error;
    if (s == fmi2Terminated) {  /* the slave never asks to end the simulation */
        *value = fmi2False;
        return fmi2OK;
    }
    return no_status(c, "fmi2GetBooleanStatus", s);
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    if (status_query(c, "fmi2GetStringStatus", value) == NULL)
        return fmi2Error;
    return no_status(c, "fmi2GetStringStatus", s);
}

#ifdef GLUE_MODEL_EXCHANGE
/* ------------------------------------------------------- model exchange */

/* The instance if it is a model-exchange one and may make this call now, else NULL
 * (refused and logged). */
static GlueInstance *me_allowed(fmi2Component c, const char *call, int modes)
{
    GlueInstance *inst = (GlueInstance *)c;
    if (inst != NULL && inst->type != fmi2ModelExchange) {
        refuse(inst, "%s is a model-exchange function, not allowed in state %s of a "
               "co-simulation instance; ignored", call, mode_name(inst->s.mode));
        return NULL;
    }
    return allowed(c, call, modes);
}

/* Whether an array of continuous states has the right size (refused and logged if not). */
static int bad_states(GlueInstance *inst, const char *call, const void *x, size_t nx)
{
    if (nx == GLUE_N_STATES && x != NULL)
        return 0;
    refuse(inst, "%s: nx = %zu%s, this FMU has %d continuous states", call, nx,
           x == NULL ? " with a NULL array" : "", GLUE_N_STATES);
    return 1;
}

fmi2Status fmi2EnterEventMode(fmi2Component c)
{
    return enter_mode(me_allowed(c, "fmi2EnterEventMode", ME_MODES), MODE_EVENT);
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo)
{
    GlueInstance *inst = me_allowed(c, "fmi2NewDiscreteStates", MODE_EVENT);
    int defined = 0;
    double next = 0.0;
    if (inst == NULL)
        return fmi2Error;
    if (eventInfo == NULL)
        return refuse(inst, "fmi2NewDiscreteStates: eventInfo is NULL");
    glue_model_next_time_event(inst->model, inst, &defined, &next);
    /* no discrete states: one call settles the event; the states stay continuous */
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    eventInfo->nextEventTimeDefined = defined ? fmi2True : fmi2False;
    eventInfo->nextEventTime = defined ? next : 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c)
{
    return enter_mode(me_allowed(c, "fmi2EnterContinuousTimeMode", MODE_EVENT), MODE_CONTINUOUS);
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation)
{
    GlueInstance *inst = me_allowed(c, "fmi2CompletedIntegratorStep", MODE_CONTINUOUS);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (inst == NULL)
        return fmi2Error;
    if (enterEventMode)  /* no step events */
        *enterEventMode = fmi2False;
    if (terminateSimulation)
        *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time)
{
    GlueInstance *inst = me_allowed(c, "fmi2SetTime", ME_MODES);
    if (inst == NULL)
        return fmi2Error;
    if (!isfinite(time))
        return refuse(inst, "fmi2SetTime: time %.17g is not finite; ignored", time);
    glue_model_set_time(inst->model, time);
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx)
{
    GlueInstance *inst = me_allowed(c, "fmi2SetContinuousStates", MODE_CONTINUOUS);
    char why[GLUE_MESSAGE_SIZE];
    if (inst == NULL || bad_states(inst, "fmi2SetContinuousStates", x, nx))
        return fmi2Error;
    if (glue_model_set_states(inst->model, x, why, sizeof why))
        return refuse(inst, "fmi2SetContinuousStates: %s", why);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx)
{
    GlueInstance *inst = me_allowed(c, "fmi2GetDerivatives", MODE_INITIALIZATION | ME_MODES |
                                    MODE_TERMINATED);
    char why[GLUE_MESSAGE_SIZE];
    if (inst == NULL || bad_states(inst, "fmi2GetDerivatives", derivatives, nx))
        return fmi2Error;
    if (glue_model_derivatives(inst->model, derivatives, why, sizeof why))
        return refuse(inst, "fmi2GetDerivatives: %s", why);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni)
{
    GlueInstance *inst = me_allowed(c, "fmi2GetEventIndicators", ANY_MODE);
    (void)eventIndicators;
    if (inst == NULL)
        return fmi2Error;
    return ni == 0 ? fmi2OK : refuse(inst, "fmi2GetEventIndicators: ni = %zu, this FMU has "
                                     "no event indicators (only time events)", ni);
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx)
{
    GlueInstance *inst = me_allowed(c, "fmi2GetContinuousStates", ANY_MODE);
    if (inst == NULL || bad_states(inst, "fmi2GetContinuousStates", x, nx))
        return fmi2Error;
    glue_model_get_states(inst->model, x);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx)
{
    GlueInstance *inst = me_allowed(c, "fmi2GetNominalsOfContinuousStates", ANY_MODE);
    size_t i;
    if (inst == NULL || bad_states(inst, "fmi2GetNominalsOfContinuousStates", x_nominal, nx))
        return fmi2Error;
    for (i = 0; i < nx; i++)
        x_nominal[i] = 1.0;
    return fmi2OK;
}
#endif /* GLUE_MODEL_EXCHANGE */

#ifdef GLUE_PROBE
/* Test builds only (-DGLUE_PROBE): the model's probe values of the last step. */
FMI2_Export void glue_probe(fmi2Component c, double *out)
{
    if (c != NULL && out != NULL)
        glue_model_probe(((GlueInstance *)c)->model, out);
}
#endif
