/*
 * native_host.c -- a plain-C FMI 2.0 co-simulation master for the native filter FMU
 * (no Python in the process), built for linux64 and win64 (run under wine).
 *
 * Usage:
 *   native_host replay LIBRARY GUID IN OUT
 *   native_host cycles LIBRARY GUID IN NCYCLES NSTEPS
 *   native_host probe LIBRARY GUID IN OUT
 *
 * IN (binary, little-endian, written by tests/test_native_fmu.py):
 *   int32 B, N, NIN, NREAL, NINT, NBOOL; double h;
 *   uint32 vr_in[NIN], vr_real[NREAL], vr_int[NINT], vr_bool[NBOOL];
 *   double inputs[B][N][NIN]             (u then y of every step of every flight)
 * replay: every flight in a fresh instance; OUT gets, per flight and step, doubles
 *   [status, reals..., ints..., bools...] after the doStep; prints the median over the
 *   flights of the processor time per step (set inputs, doStep, get outputs).
 * probe: as replay on a library built with -DGLUE_PROBE (a test build, never shipped),
 *   every row followed by the GLUE_PROBE_N = 3 values of glue_probe (the diagnosis score
 *   and fit, the seed's latched isolation: the kernel's diagnostics, no FMU variable).
 * cycles: NCYCLES times instantiate, NSTEPS steps of flight 0 with a serialized FMU
 *   state round trip half-way, replay of the second half from the restored state,
 *   free; prints "cycle <c> identical <0|1>" (the replay reproduces the outputs bit
 *   for bit).  Exit 0 on success, 1 on an FMI error, 2 on bad usage or files.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "host_common.h"

typedef struct {
    int32_t B, N, nin, nreal, nint, nbool;
    double h;
    fmi2ValueReference *vin, *vreal, *vint, *vbool;
    double *inputs;
} Flights;

static int read_flights(const char *path, Flights *f)
{
    FILE *fp = fopen(path, "rb");
    size_t n;
    if (fp == NULL || fread(&f->B, 4, 6, fp) != 6 || fread(&f->h, 8, 1, fp) != 1)
        return 1;
    f->vin = malloc(4 * (size_t)f->nin);
    f->vreal = malloc(4 * (size_t)f->nreal + 4);
    f->vint = malloc(4 * (size_t)f->nint + 4);
    f->vbool = malloc(4 * (size_t)f->nbool + 4);
    n = (size_t)f->B * f->N * f->nin;
    f->inputs = malloc(8 * n);
    if (fread(f->vin, 4, f->nin, fp) != (size_t)f->nin ||
        fread(f->vreal, 4, f->nreal, fp) != (size_t)f->nreal ||
        fread(f->vint, 4, f->nint, fp) != (size_t)f->nint ||
        fread(f->vbool, 4, f->nbool, fp) != (size_t)f->nbool || fread(f->inputs, 8, n, fp) != n)
        return 1;
    fclose(fp);
    return 0;
}

static void free_flights(Flights *f)
{
    free(f->vin); free(f->vreal); free(f->vint); free(f->vbool); free(f->inputs);
}

/* processor time in ns (C99 clock(): microsecond resolution, so a whole flight is timed) */
static double now_ns(void) { return 1e9 * (double)clock() / CLOCKS_PER_SEC; }

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

typedef struct {
    fmi2InstantiateTYPE *instantiate; fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup; fmi2EnterInitializationModeTYPE *enter;
    fmi2ExitInitializationModeTYPE *exit_init; fmi2SetRealTYPE *set_real;
    fmi2GetRealTYPE *get_real; fmi2GetIntegerTYPE *get_int; fmi2GetBooleanTYPE *get_bool;
    fmi2DoStepTYPE *do_step; fmi2GetFMUstateTYPE *get_state; fmi2SetFMUstateTYPE *set_state;
    fmi2FreeFMUstateTYPE *free_state; fmi2SerializedFMUstateSizeTYPE *state_size;
    fmi2SerializeFMUstateTYPE *serialize; fmi2DeSerializeFMUstateTYPE *deserialize;
    fmi2TerminateTYPE *terminate;
} Api;

typedef void probe_fn(fmi2Component, double *);
enum { PROBE_N = 3 };

static const fmi2CallbackFunctions callbacks = {host_logger, calloc, free, NULL, NULL};

/* One step: inputs of step k of flight b, doStep, outputs into row (status first). */
static fmi2Status step(const Api *api, fmi2Component c, const Flights *f, int b, int k,
                       double *row)
{
    fmi2Integer ints[64];
    fmi2Boolean bools[64];
    fmi2Status s;
    int i;
    api->set_real(c, f->vin, f->nin, f->inputs + ((size_t)b * f->N + k) * f->nin);
    s = api->do_step(c, k * f->h, f->h, fmi2True);
    row[0] = s;
    api->get_real(c, f->vreal, f->nreal, row + 1);
    api->get_int(c, f->vint, f->nint, ints);
    api->get_bool(c, f->vbool, f->nbool, bools);
    for (i = 0; i < f->nint; i++)
        row[1 + f->nreal + i] = ints[i];
    for (i = 0; i < f->nbool; i++)
        row[1 + f->nreal + f->nint + i] = bools[i];
    return s;
}

static fmi2Component start(const Api *api, const char *guid)
{
    fmi2Component c = api->instantiate("native", fmi2CoSimulation, guid, "", &callbacks,
                                       fmi2False, fmi2False);
    if (c == NULL || api->setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) > fmi2Warning ||
        api->enter(c) > fmi2Warning || api->exit_init(c) > fmi2Warning)
        return NULL;
    return c;
}

static int replay(const Api *api, const char *guid, const Flights *f, const char *out_path,
                  probe_fn *probe)
{
    int base = 1 + f->nreal + f->nint + f->nbool, b, k;
    int width = base + (probe ? PROBE_N : 0);
    double *row = malloc(sizeof(double) * width), *ns = malloc(sizeof(double) * f->B);
    FILE *out = fopen(out_path, "wb");
    if (out == NULL)
        return 2;
    for (b = 0; b < f->B; b++) {
        fmi2Component c = start(api, guid);
        if (c == NULL)
            return 1;
        double t0 = now_ns(), spent = 0.0;
        for (k = 0; k < f->N; k++) {
            step(api, c, f, b, k, row);
            if (probe)
                probe(c, row + base);
            spent -= now_ns();  /* the file output is not timed */
            fwrite(row, sizeof(double), width, out);
            spent += now_ns();
        }
        ns[b] = (now_ns() - t0 - spent) / f->N;
        api->terminate(c);
        api->free_instance(c);
    }
    fclose(out);
    qsort(ns, (size_t)f->B, sizeof(double), cmp_double);
    printf("median_ns_per_step %.1f\n", ns[f->B / 2]);  /* median over flights */
    free(row);
    free(ns);
    return 0;
}

static int cycles(const Api *api, const char *guid, const Flights *f, int ncycles, int nsteps)
{
    int width = 1 + f->nreal + f->nint + f->nbool, c, k;
    double *first = malloc(sizeof(double) * width * nsteps), *again = malloc(sizeof(double) * width);
    for (c = 0; c < ncycles; c++) {
        fmi2Component inst = start(api, guid);
        fmi2FMUstate state = NULL, restored = NULL;
        fmi2Byte *bytes;
        size_t size;
        int identical = 1;
        if (inst == NULL)
            return 1;
        for (k = 0; k < nsteps; k++) {
            if (k == nsteps / 2) {
                CHECK(api->get_state(inst, &state));
                CHECK(api->state_size(inst, state, &size));
                bytes = malloc(size);
                CHECK(api->serialize(inst, state, bytes, size));
                CHECK(api->free_state(inst, &state));
                CHECK(api->deserialize(inst, bytes, size, &restored));
                free(bytes);
            }
            step(api, inst, f, 0, k % f->N, first + (size_t)k * width);
        }
        CHECK(api->set_state(inst, restored));
        for (k = nsteps / 2; k < nsteps; k++) {
            step(api, inst, f, 0, k % f->N, again);
            identical &= memcmp(again, first + (size_t)k * width, sizeof(double) * width) == 0;
        }
        CHECK(api->free_state(inst, &restored));
        CHECK(api->terminate(inst));
        api->free_instance(inst);
        printf("cycle %d identical %d\n", c, identical);
    }
    free(first);
    free(again);
    return 0;
}

int main(int argc, char **argv)
{
    Flights f;
    Api api;
    lib_handle lib;
    int rc;
    int replaying = argc > 1 && (strcmp(argv[1], "replay") == 0 || strcmp(argv[1], "probe") == 0);
    if (argc < 5 || (replaying ? argc != 6 : argc != 7)) {
        fprintf(stderr, "usage: %s replay|probe LIB GUID IN OUT | cycles LIB GUID IN NCYCLES "
                "NSTEPS\n", argv[0]);
        return 2;
    }
    if (read_flights(argv[4], &f)) {
        fprintf(stderr, "cannot read %s\n", argv[4]);
        return 2;
    }
    lib = lib_open(argv[2]);
    if (lib == NULL) {
        fprintf(stderr, "cannot load %s: %s\n", argv[2], lib_error());
        return 1;
    }
    {
        LOAD(fmi2InstantiateTYPE *, fmi2Instantiate) LOAD(fmi2FreeInstanceTYPE *, fmi2FreeInstance)
        LOAD(fmi2SetupExperimentTYPE *, fmi2SetupExperiment)
        LOAD(fmi2EnterInitializationModeTYPE *, fmi2EnterInitializationMode)
        LOAD(fmi2ExitInitializationModeTYPE *, fmi2ExitInitializationMode)
        LOAD(fmi2SetRealTYPE *, fmi2SetReal) LOAD(fmi2GetRealTYPE *, fmi2GetReal)
        LOAD(fmi2GetIntegerTYPE *, fmi2GetInteger) LOAD(fmi2GetBooleanTYPE *, fmi2GetBoolean)
        LOAD(fmi2DoStepTYPE *, fmi2DoStep) LOAD(fmi2GetFMUstateTYPE *, fmi2GetFMUstate)
        LOAD(fmi2SetFMUstateTYPE *, fmi2SetFMUstate) LOAD(fmi2FreeFMUstateTYPE *, fmi2FreeFMUstate)
        LOAD(fmi2SerializedFMUstateSizeTYPE *, fmi2SerializedFMUstateSize)
        LOAD(fmi2SerializeFMUstateTYPE *, fmi2SerializeFMUstate)
        LOAD(fmi2DeSerializeFMUstateTYPE *, fmi2DeSerializeFMUstate)
        LOAD(fmi2TerminateTYPE *, fmi2Terminate)
        Api a = {fmi2Instantiate, fmi2FreeInstance, fmi2SetupExperiment,
                 fmi2EnterInitializationMode, fmi2ExitInitializationMode, fmi2SetReal,
                 fmi2GetReal, fmi2GetInteger, fmi2GetBoolean, fmi2DoStep, fmi2GetFMUstate,
                 fmi2SetFMUstate, fmi2FreeFMUstate, fmi2SerializedFMUstateSize,
                 fmi2SerializeFMUstate, fmi2DeSerializeFMUstate, fmi2Terminate};
        api = a;
    }
    if (strcmp(argv[1], "probe") == 0) {
        probe_fn *probe = (probe_fn *)lib_symbol(lib, "glue_probe");
        if (probe == NULL) {
            fprintf(stderr, "%s has no glue_probe (build it with -DGLUE_PROBE)\n", argv[2]);
            return 2;
        }
        rc = replay(&api, argv[3], &f, argv[5], probe);
    } else
        rc = replaying ? replay(&api, argv[3], &f, argv[5], NULL)
             : cycles(&api, argv[3], &f, atoi(argv[5]), atoi(argv[6]));
    lib_close(lib);
    free_flights(&f);
    return rc;
}
