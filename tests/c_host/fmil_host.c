/*
 * fmil_host.c -- an FMI 2.0 co-simulation master built on FMI Library (FMIL,
 * the library behind the FMU Compliance Checker, PyFMI and OpenModelica's FMU
 * import), so the test sees the FMU the way those C/C++ tools load it: FMIL
 * unzips it, parses modelDescription.xml and loads the binary by itself.
 *
 * Usage:
 *   fmil_host FMU UNZIP_DIR INPUT_CSV [NAME=VALUE ...]
 *
 * INPUT_CSV has a header "time,<input name>,..." (e.g. time,u[1],...,u[5]) and
 * one row per communication point t_0 < t_1 < ... < t_N.  The inputs of row k
 * are held over [t_k, t_{k+1}] (zero-order hold), so the step sizes are the
 * differences of the time column.  NAME=VALUE sets the start value of a Real or
 * Integer variable (by name, in initialization mode).
 *
 * UNZIP_DIR is created when missing (FMIL's unzip gives up silently otherwise).
 *
 * Prints CSV to stdout: a header "time,<output name>,..." with every variable
 * of causality output in the order of the model description, then one row per
 * communication point t_0 .. t_N (%.17g, the outputs at t_0 after
 * initialization with row 0's inputs).  Exit status 0 on success, 1 on an
 * FMIL or FMI error (the reason on stderr), 2 on a usage error.
 */
#define _POSIX_C_SOURCE 200809L /* mkdir, stat */
#include "fmil_common.h"

static fmi2_import_variable_t *variable(fmi2_import_t *fmu, const char *name)
{
    fmi2_import_variable_t *v = fmi2_import_get_variable_by_name(fmu, name);
    if (v == NULL) fprintf(stderr, "no variable named '%s' in the model description\n", name);
    return v;
}

#define CHECK(call)                                                                  \
    do {                                                                             \
        fmi2_status_t s_ = (call);                                                   \
        if (s_ != fmi2_status_ok && s_ != fmi2_status_warning) {                     \
            fprintf(stderr, "%s failed: %s\n", #call, fmi2_status_to_string(s_));    \
            goto fail;                                                               \
        }                                                                            \
    } while (0)

int main(int argc, char **argv)
{
    int rc = 1, instantiated = 0, dll_loaded = 0;
    jm_callbacks callbacks;
    fmi_import_context_t *context = NULL;
    fmi2_import_t *fmu = NULL;
    fmi2_import_variable_list_t *outputs = NULL;
    FILE *csv = NULL;
    static char line[MAX_LINE];
    char *fields[MAX_COLS];
    fmi2_value_reference_t vr_in[MAX_COLS];
    double u[MAX_COLS], *y = NULL, t = 0.0;
    int n_in = 0, have_row = 0;
    size_t n_out;
    const fmi2_value_reference_t *vr_out;

    if (argc < 4) {
        fprintf(stderr, "usage: %s FMU UNZIP_DIR INPUT_CSV [NAME=VALUE ...]\n", argv[0]);
        return 2;
    }

    /* The API sequence of the FMIL documentation. */
    fmu = fmil_open(argv[1], argv[2], &callbacks, &context);
    if (fmu == NULL) goto fail;
    if (fmil_load(fmu, "fmil_host", &callbacks, &dll_loaded, &instantiated)) goto fail;

    /* Inputs: the CSV header names them. */
    csv = fopen(argv[3], "r");
    if (csv == NULL) { perror(argv[3]); goto fail; }
    if (fgets(line, sizeof line, csv) == NULL) { fprintf(stderr, "empty input CSV\n"); goto fail; }
    n_in = split_csv(line, fields, MAX_COLS) - 1;
    if (strcmp(fields[0], "time") != 0) {
        fprintf(stderr, "the first column of the input CSV must be 'time'\n");
        goto fail;
    }
    for (int j = 0; j < n_in; ++j) {
        fmi2_import_variable_t *v = variable(fmu, fields[j + 1]);
        if (v == NULL) goto fail;
        if (fmi2_import_get_causality(v) != fmi2_causality_enu_input ||
            fmi2_import_get_variable_base_type(v) != fmi2_base_type_real) {
            fprintf(stderr, "'%s' is not a Real input\n", fields[j + 1]);
            goto fail;
        }
        vr_in[j] = fmi2_import_get_variable_vr(v);
    }

    /* Outputs: every variable of causality output. */
    outputs = fmi2_import_get_outputs_list(fmu);
    n_out = fmi2_import_get_variable_list_size(outputs);
    vr_out = fmi2_import_get_value_reference_list(outputs);
    y = malloc(sizeof *y * (n_out ? n_out : 1));
    if (y == NULL) goto fail;

    CHECK(fmi2_import_setup_experiment(fmu, fmi2_false, 0.0, 0.0, fmi2_false, 0.0));
    CHECK(fmi2_import_enter_initialization_mode(fmu));
    for (int a = 4; a < argc; ++a) {
        char name[512], *eq = strchr(argv[a], '=');
        fmi2_import_variable_t *v;
        fmi2_value_reference_t vr;
        if (eq == NULL || (size_t)(eq - argv[a]) >= sizeof name) {
            fprintf(stderr, "start value '%s' is not NAME=VALUE\n", argv[a]);
            goto fail;
        }
        memcpy(name, argv[a], (size_t)(eq - argv[a]));
        name[eq - argv[a]] = '\0';
        if ((v = variable(fmu, name)) == NULL) goto fail;
        vr = fmi2_import_get_variable_vr(v);
        switch (fmi2_import_get_variable_base_type(v)) {
        case fmi2_base_type_real: {
            double value = strtod(eq + 1, NULL);
            CHECK(fmi2_import_set_real(fmu, &vr, 1, &value));
            break;
        }
        case fmi2_base_type_int: {
            int value = atoi(eq + 1);
            CHECK(fmi2_import_set_integer(fmu, &vr, 1, &value));
            break;
        }
        default:
            fprintf(stderr, "'%s' is neither Real nor Integer\n", name);
            goto fail;
        }
    }

    printf("time");
    for (size_t i = 0; i < n_out; ++i)
        printf(",%s", fmi2_import_get_variable_name(fmi2_import_get_variable(outputs, i)));
    printf("\n");

    /* Row k's inputs are set at t_k, then the step to t_{k+1} (the next row's time). */
    while (fgets(line, sizeof line, csv) != NULL) {
        double t_row;
        if (line[0] == '\n' || line[0] == '\r' || line[0] == '\0') continue;
        if (split_csv(line, fields, MAX_COLS) != n_in + 1) {
            fprintf(stderr, "a row of the input CSV does not have %d columns\n", n_in + 1);
            goto fail;
        }
        t_row = strtod(fields[0], NULL);
        if (!have_row) {
            for (int j = 0; j < n_in; ++j) u[j] = strtod(fields[j + 1], NULL);
            CHECK(fmi2_import_set_real(fmu, vr_in, (size_t)n_in, u));
            CHECK(fmi2_import_exit_initialization_mode(fmu));
            have_row = 1;
        } else {
            CHECK(fmi2_import_do_step(fmu, t, t_row - t, fmi2_true));
            for (int j = 0; j < n_in; ++j) u[j] = strtod(fields[j + 1], NULL);
            CHECK(fmi2_import_set_real(fmu, vr_in, (size_t)n_in, u));
        }
        t = t_row;
        /* The outputs at t_k, with row k's inputs set (they reach y only through D). */
        CHECK(fmi2_import_get_real(fmu, vr_out, n_out, y));
        printf("%.17g", t);
        for (size_t i = 0; i < n_out; ++i) printf(",%.17g", y[i]);
        printf("\n");
    }
    if (!have_row) { fprintf(stderr, "the input CSV has no rows\n"); goto fail; }
    CHECK(fmi2_import_terminate(fmu));
    rc = 0;

fail:
    if (csv) fclose(csv);
    free(y);
    if (outputs) fmi2_import_free_variable_list(outputs);
    fmil_close(fmu, context, dll_loaded, instantiated);
    return rc;
}
