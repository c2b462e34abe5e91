/*
 * fmil_filter_host.c -- the native filter FMU loaded through FMI Library (FMIL, the
 * library behind the FMU Compliance Checker, PyFMI and OpenModelica's FMU import):
 * FMIL unzips the FMU, parses modelDescription.xml, loads the binary; every value
 * reference used here comes from FMIL's reading of the model description.
 *
 * Usage:
 *   fmil_filter_host FMU UNZIP_DIR H INPUT_CSV OUTPUT_CSV [STATE_STEP]
 *
 * INPUT_CSV has a header "time,<input name>,..." (e.g. time,u[1],...,y[5], each a
 * Real input of the FMU) and one row per step k: the inputs are set, then
 * doStep(time_k, H).  After every doStep the host reads every Real, Integer and Boolean
 * variable of causality output (String outputs are not read) and OUTPUT_CSV gets a header
 * "status,<output name>,..." (the outputs in the order of the model description) and
 * one row per step: the doStep's fmi2Status, then the outputs (%.17g; Integers and
 * Booleans as integers).  A doStep returning fmi2Discard is recorded and the flight
 * goes on; fmi2Error or fmi2Fatal end the run.
 *
 * STATE_STEP k (0 < k < number of rows): before step k the FMU state is taken
 * (fmi2GetFMUstate), serialized, freed and deserialized; after the last step it is
 * set again (fmi2SetFMUstate) and steps k.. are flown a second time; prints
 * "state_step <k> bytes <size> identical <0|1>" (the second pass reproduces the
 * first bit for bit).
 *
 * UNZIP_DIR is created when missing.  Exit status 0 on success, 1 on an FMIL or FMI
 * error (the reason, and FMIL's log, on stderr), 2 on a usage or file error.
 */
#define _POSIX_C_SOURCE 200809L /* mkdir */
#include "fmil_common.h"

/* The outputs, split by base type for the get calls; kind[i], at[i]: where output i is. */
typedef struct {
    size_t n, nreal, nint, nbool;
    fmi2_value_reference_t *vreal, *vint, *vbool;
    int *kind;
    size_t *at;
    double *real;
    int *ints, *bools;
} Outputs;

static void free_outputs(Outputs *o)
{
    free(o->vreal); free(o->vint); free(o->vbool); free(o->kind); free(o->at);
    free(o->real); free(o->ints); free(o->bools);
}

static int prepare_outputs(fmi2_import_variable_list_t *list, Outputs *o)
{
    size_t i, m;
    memset(o, 0, sizeof *o);
    o->n = fmi2_import_get_variable_list_size(list);
    m = o->n ? o->n : 1;
    o->vreal = malloc(sizeof *o->vreal * m); o->vint = malloc(sizeof *o->vint * m);
    o->vbool = malloc(sizeof *o->vbool * m); o->kind = malloc(sizeof *o->kind * m);
    o->at = malloc(sizeof *o->at * m); o->real = malloc(sizeof *o->real * m);
    o->ints = malloc(sizeof *o->ints * m); o->bools = malloc(sizeof *o->bools * m);
    if (!o->vreal || !o->vint || !o->vbool || !o->kind || !o->at || !o->real || !o->ints ||
        !o->bools) {
        fprintf(stderr, "out of memory\n");
        return 1;
    }
    for (i = 0; i < o->n; ++i) {
        fmi2_import_variable_t *v = fmi2_import_get_variable(list, i);
        fmi2_value_reference_t vr = fmi2_import_get_variable_vr(v);
        switch (fmi2_import_get_variable_base_type(v)) {
        case fmi2_base_type_real: o->kind[i] = 0; o->at[i] = o->nreal; o->vreal[o->nreal++] = vr; break;
        case fmi2_base_type_int: o->kind[i] = 1; o->at[i] = o->nint; o->vint[o->nint++] = vr; break;
        case fmi2_base_type_bool: o->kind[i] = 2; o->at[i] = o->nbool; o->vbool[o->nbool++] = vr; break;
        default: o->kind[i] = 3; break; /* a String or Enumeration: not written */
        }
    }
    return 0;
}

static int failed(fmi2_status_t s, const char *what)
{
    if (s == fmi2_status_ok || s == fmi2_status_warning) return 0;
    fprintf(stderr, "%s failed: %s\n", what, fmi2_status_to_string(s));
    return 1;
}

#define CHECK(call) do { if (failed((call), #call)) goto fail; } while (0)

/* Step k: set the inputs, doStep, read every output into row (status first).
 * Returns 0, or 1 on an FMI error (fmi2Discard is recorded, not an error). */
static int step(fmi2_import_t *fmu, const fmi2_value_reference_t *vin, size_t nin,
                const double *in, double t, double h, Outputs *o, double *row)
{
    fmi2_status_t s;
    size_t i;
    if (failed(fmi2_import_set_real(fmu, vin, nin, in), "fmi2SetReal")) return 1;
    s = fmi2_import_do_step(fmu, t, h, fmi2_true);
    if (s != fmi2_status_discard && failed(s, "fmi2DoStep")) return 1;
    row[0] = s;
    if (failed(fmi2_import_get_real(fmu, o->vreal, o->nreal, o->real), "fmi2GetReal") ||
        failed(fmi2_import_get_integer(fmu, o->vint, o->nint, o->ints), "fmi2GetInteger") ||
        failed(fmi2_import_get_boolean(fmu, o->vbool, o->nbool, o->bools), "fmi2GetBoolean"))
        return 1;
    for (i = 0; i < o->n; ++i)
        row[1 + i] = o->kind[i] == 0 ? o->real[o->at[i]]
                     : o->kind[i] == 1 ? (double)o->ints[o->at[i]]
                     : o->kind[i] == 2 ? (double)o->bools[o->at[i]] : 0.0;
    return 0;
}

/* The input CSV: names (looked up as Real inputs) and rows; 0 or 2 (bad file). */
static int read_inputs(fmi2_import_t *fmu, const char *path, fmi2_value_reference_t *vin,
                       size_t *nin, double **times, double **values, size_t *nrows)
{
    static char line[MAX_LINE];
    char *fields[MAX_COLS];
    size_t cap = 0, j;
    int n;
    FILE *csv = fopen(path, "r");
    *times = NULL; *values = NULL; *nrows = 0;
    if (csv == NULL) { perror(path); return 2; }
    if (fgets(line, sizeof line, csv) == NULL || (n = split_csv(line, fields, MAX_COLS)) < 2 ||
        strcmp(fields[0], "time") != 0) {
        fprintf(stderr, "%s: the header must be time,<input name>,...\n", path);
        fclose(csv);
        return 2;
    }
    *nin = (size_t)n - 1;
    for (j = 0; j < *nin; ++j) {
        fmi2_import_variable_t *v = fmi2_import_get_variable_by_name(fmu, fields[j + 1]);
        if (v == NULL || fmi2_import_get_causality(v) != fmi2_causality_enu_input ||
            fmi2_import_get_variable_base_type(v) != fmi2_base_type_real) {
            fprintf(stderr, "'%s' is not a Real input of the FMU\n", fields[j + 1]);
            fclose(csv);
            return 2;
        }
        vin[j] = fmi2_import_get_variable_vr(v);
    }
    while (fgets(line, sizeof line, csv) != NULL) {
        if (line[0] == '\n' || line[0] == '\r' || line[0] == '\0') continue;
        if (split_csv(line, fields, MAX_COLS) != n) {
            fprintf(stderr, "%s: row %zu does not have %d columns\n", path, *nrows + 1, n);
            fclose(csv);
            return 2;
        }
        if (*nrows == cap) {
            double *t2, *v2;
            cap = cap ? 2 * cap : 1024;
            t2 = realloc(*times, sizeof **times * cap);
            if (t2 != NULL) *times = t2;
            v2 = realloc(*values, sizeof **values * cap * *nin);
            if (v2 != NULL) *values = v2;
            if (t2 == NULL || v2 == NULL) { fprintf(stderr, "out of memory\n"); fclose(csv); return 2; }
        }
        (*times)[*nrows] = strtod(fields[0], NULL);
        for (j = 0; j < *nin; ++j) (*values)[*nrows * *nin + j] = strtod(fields[j + 1], NULL);
        ++*nrows;
    }
    fclose(csv);
    if (*nrows == 0) { fprintf(stderr, "%s has no rows\n", path); return 2; }
    return 0;
}

static int write_outputs(const char *path, fmi2_import_variable_list_t *list, const Outputs *o,
                         const double *rows, size_t nrows)
{
    size_t k, i, w = 1 + o->n;
    FILE *out = fopen(path, "w");
    if (out == NULL) { perror(path); return 2; }
    fprintf(out, "status");
    for (i = 0; i < o->n; ++i)
        if (o->kind[i] != 3)
            fprintf(out, ",%s", fmi2_import_get_variable_name(fmi2_import_get_variable(list, i)));
    fprintf(out, "\n");
    for (k = 0; k < nrows; ++k) {
        fprintf(out, "%d", (int)rows[k * w]);
        for (i = 0; i < o->n; ++i) {
            double x = rows[k * w + 1 + i];
            if (o->kind[i] == 0) fprintf(out, ",%.17g", x);
            else if (o->kind[i] != 3) fprintf(out, ",%d", (int)x);
        }
        fprintf(out, "\n");
    }
    return fclose(out) == 0 ? 0 : 2;
}

/* Second pass over steps k0.. from the restored state; 1 when bit-identical, -1 on error. */
static int replay_from(fmi2_import_t *fmu, fmi2_FMU_state_t state, size_t k0,
                       const fmi2_value_reference_t *vin, size_t nin, const double *times,
                       const double *values, size_t nrows, double h, Outputs *o,
                       const double *rows)
{
    size_t k, w = 1 + o->n;
    int identical = 1;
    double *again = malloc(sizeof *again * w);
    if (again == NULL || failed(fmi2_import_set_fmu_state(fmu, state), "fmi2SetFMUstate")) {
        free(again);
        return -1;
    }
    for (k = k0; k < nrows; ++k) {
        if (step(fmu, vin, nin, values + k * nin, times[k], h, o, again)) {
            free(again);
            return -1;
        }
        identical &= memcmp(again, rows + k * w, sizeof *again * w) == 0;
    }
    free(again);
    return identical;
}

int main(int argc, char **argv)
{
    int rc = 1, instantiated = 0, dll_loaded = 0, have_state = 0, identical;
    jm_callbacks callbacks;
    fmi_import_context_t *context = NULL;
    fmi2_import_t *fmu = NULL;
    fmi2_import_variable_list_t *outputs = NULL;
    fmi2_value_reference_t vin[MAX_COLS];
    fmi2_FMU_state_t state = NULL;
    fmi2_byte_t *bytes = NULL;
    Outputs o;
    double h, *times = NULL, *values = NULL, *rows = NULL;
    size_t nin = 0, nrows = 0, k, state_step = 0, size = 0;
    char *end;

    memset(&o, 0, sizeof o);
    if (argc != 6 && argc != 7) {
        fprintf(stderr, "usage: %s FMU UNZIP_DIR H INPUT_CSV OUTPUT_CSV [STATE_STEP]\n", argv[0]);
        return 2;
    }
    h = strtod(argv[3], &end);
    if (*end != '\0' || !(h > 0.0)) { fprintf(stderr, "H '%s' is not a positive number\n", argv[3]); return 2; }
    if (argc == 7) {
        long s = strtol(argv[6], &end, 10);
        if (*end != '\0' || s <= 0) { fprintf(stderr, "STATE_STEP '%s' is not positive\n", argv[6]); return 2; }
        state_step = (size_t)s;
    }
    fmu = fmil_open(argv[1], argv[2], &callbacks, &context);
    if (fmu == NULL) goto fail;
    if (state_step && !fmi2_import_get_capability(fmu, fmi2_cs_canGetAndSetFMUstate)) {
        fprintf(stderr, "the FMU does not declare canGetAndSetFMUstate\n");
        goto fail;
    }
    rc = read_inputs(fmu, argv[4], vin, &nin, &times, &values, &nrows);
    if (rc != 0) goto fail;
    rc = 1;
    if (state_step >= nrows) {
        fprintf(stderr, "STATE_STEP %zu is not before the last of %zu rows\n", state_step, nrows);
        rc = 2;
        goto fail;
    }
    outputs = fmi2_import_get_outputs_list(fmu);
    if (outputs == NULL || prepare_outputs(outputs, &o)) goto fail;
    rows = malloc(sizeof *rows * nrows * (1 + o.n));
    if (rows == NULL) { fprintf(stderr, "out of memory\n"); goto fail; }

    if (fmil_load(fmu, "fmil_filter", &callbacks, &dll_loaded, &instantiated)) goto fail;
    CHECK(fmi2_import_setup_experiment(fmu, fmi2_false, 0.0, times[0], fmi2_false, 0.0));
    CHECK(fmi2_import_enter_initialization_mode(fmu));
    CHECK(fmi2_import_exit_initialization_mode(fmu));

    for (k = 0; k < nrows; ++k) {
        if (state_step && k == state_step) {
            fmi2_FMU_state_t taken = NULL;
            CHECK(fmi2_import_get_fmu_state(fmu, &taken));
            CHECK(fmi2_import_serialized_fmu_state_size(fmu, taken, &size));
            bytes = malloc(size ? size : 1);
            if (bytes == NULL) { fprintf(stderr, "out of memory\n"); fmi2_import_free_fmu_state(fmu, &taken); goto fail; }
            if (failed(fmi2_import_serialize_fmu_state(fmu, taken, bytes, size), "fmi2SerializeFMUstate")) {
                fmi2_import_free_fmu_state(fmu, &taken);
                goto fail;
            }
            CHECK(fmi2_import_free_fmu_state(fmu, &taken));
            CHECK(fmi2_import_de_serialize_fmu_state(fmu, bytes, size, &state));
            have_state = 1;
            free(bytes);
            bytes = NULL;
        }
        if (step(fmu, vin, nin, values + k * nin, times[k], h, &o, rows + k * (1 + o.n)))
            goto fail;
    }
    if (have_state) {
        identical = replay_from(fmu, state, state_step, vin, nin, times, values, nrows, h, &o, rows);
        if (identical < 0) goto fail;
        printf("state_step %zu bytes %zu identical %d\n", state_step, size, identical);
    }
    CHECK(fmi2_import_terminate(fmu));
    rc = write_outputs(argv[5], outputs, &o, rows, nrows);

fail:
    if (have_state) fmi2_import_free_fmu_state(fmu, &state);
    free(bytes);
    free(rows);
    free(times);
    free(values);
    free_outputs(&o);
    if (outputs) fmi2_import_free_variable_list(outputs);
    fmil_close(fmu, context, dll_loaded, instantiated);
    return rc;
}
