/*
 * fmil_common.h -- what the FMI Library hosts (fmil_host.c for the plants,
 * fmil_filter_host.c for the native filter) share: FMIL's logger, a CSV line
 * splitter, and opening an FMI 2.0 co-simulation FMU the way the FMIL
 * documentation does (unzip, version, parse the model description).
 */
#ifndef FMIL_COMMON_H
#define FMIL_COMMON_H

#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include <fmilib.h>

#define MAX_COLS 256
#define MAX_LINE 65536

static void fmil_logger(jm_callbacks *cb, jm_string module, jm_log_level_enu_t level,
                        jm_string message)
{
    (void)cb;
    fprintf(stderr, "[FMIL %s] %s: %s\n", jm_log_level_to_string(level), module, message);
}

/* Split a CSV line in place; returns the number of fields. */
static int split_csv(char *line, char **fields, int max)
{
    int n = 0;
    char *p = line;
    line[strcspn(line, "\r\n")] = '\0';
    while (n < max) {
        fields[n++] = p;
        p = strchr(p, ',');
        if (p == NULL) break;
        *p++ = '\0';
    }
    return n;
}

/* Unzip FMU into DIR (created when missing: FMIL's unzip gives up silently otherwise),
 * check it is FMI 2.0 with co-simulation and parse its model description.  Fills the
 * callbacks and the context (free it with fmi_import_free_context even on failure);
 * returns the import, or NULL with the reason on stderr. */
static fmi2_import_t *fmil_open(const char *fmu_path, const char *dir, jm_callbacks *cb,
                                fmi_import_context_t **context)
{
    fmi2_import_t *fmu;
    *context = NULL;
    if (mkdir(dir, 0700) != 0 && errno != EEXIST) {
        fprintf(stderr, "cannot create %s: %s\n", dir, strerror(errno));
        return NULL;
    }
    cb->malloc = malloc;
    cb->calloc = calloc;
    cb->realloc = realloc;
    cb->free = free;
    cb->logger = fmil_logger;
    cb->log_level = jm_log_level_warning;
    cb->context = NULL;
    *context = fmi_import_allocate_context(cb);
    if (*context == NULL) { fprintf(stderr, "fmi_import_allocate_context failed\n"); return NULL; }
    if (fmi_import_get_fmi_version(*context, fmu_path, dir) != fmi_version_2_0_enu) {
        fprintf(stderr, "%s is not an FMI 2.0 FMU (or could not be unzipped): %s\n", fmu_path,
                jm_get_last_error(cb));
        return NULL;
    }
    fmu = fmi2_import_parse_xml(*context, dir, NULL);
    if (fmu == NULL) {
        fprintf(stderr, "fmi2_import_parse_xml failed: %s\n", jm_get_last_error(cb));
        return NULL;
    }
    if (!(fmi2_import_get_fmu_kind(fmu) & fmi2_fmu_kind_cs)) {
        fprintf(stderr, "the FMU has no co-simulation interface\n");
        fmi2_import_free(fmu);
        return NULL;
    }
    return fmu;
}

/* Load the binary (FMIL's default callbacks: the FMU's log goes to fmil_logger) and
 * instantiate it for co-simulation; *dll_loaded and *instantiated say what to undo.
 * Returns 0, or 1 with the reason on stderr. */
static int fmil_load(fmi2_import_t *fmu, const char *instance, jm_callbacks *cb,
                     int *dll_loaded, int *instantiated)
{
    if (fmi2_import_create_dllfmu(fmu, fmi2_fmu_kind_cs, NULL) != jm_status_success) {
        fprintf(stderr, "fmi2_import_create_dllfmu failed: %s\n", jm_get_last_error(cb));
        return 1;
    }
    *dll_loaded = 1;
    if (fmi2_import_instantiate(fmu, instance, fmi2_cosimulation, NULL, fmi2_false) !=
        jm_status_success) {
        fprintf(stderr, "fmi2_import_instantiate failed: %s\n", jm_get_last_error(cb));
        return 1;
    }
    *instantiated = 1;
    return 0;
}

/* Undo fmil_open and fmil_load, whatever of them succeeded. */
static void fmil_close(fmi2_import_t *fmu, fmi_import_context_t *context, int dll_loaded,
                       int instantiated)
{
    if (instantiated) fmi2_import_free_instance(fmu);
    if (dll_loaded) fmi2_import_destroy_dllfmu(fmu);
    if (fmu) fmi2_import_free(fmu);
    if (context) fmi_import_free_context(context);
}

#endif
