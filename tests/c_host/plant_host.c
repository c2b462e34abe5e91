/*
 * plant_host.c -- a minimal plain-C FMI 2.0 co-simulation master for the plant
 * FMU (no Python): it shows that the binary runs in any host, and the test
 * compares what it prints with scipy.
 *
 * Usage:
 *   plant_host LIBRARY GUID NU NY NSTEPS H VR_FAULT_SURFACE VR_FAULT_DEGREE
 *              VR_FAULT_ONSET SURFACE DEGREE ONSET
 *
 * Inputs (value references 0..NU-1) are held over each step k at
 *   u_j = 0.01 (j + 1) (-1)^(k / 25)     (a square wave of period 50 steps),
 * which is exact in binary-independent arithmetic, so the test can rebuild it.
 * Prints one line per communication point: t y_1 ... y_NY (%.17g).
 * Exit status 0 on success, 1 on any FMI error (after printing the reason).
 *
 * The same source builds for win64 (x86_64-w64-mingw32-gcc) and loads the
 * FMU's DLL there: the only platform difference is how a library is opened,
 * hidden behind lib_open / lib_symbol / lib_close of host_common.h.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "host_common.h"

int main(int argc, char **argv)
{
    if (argc != 13) {
        fprintf(stderr, "usage: %s LIBRARY GUID NU NY NSTEPS H VR_FAULT_SURFACE VR_FAULT_DEGREE "
                "VR_FAULT_ONSET SURFACE DEGREE ONSET\n", argv[0]);
        return 2;
    }
    const char *library = argv[1], *guid = argv[2];
    int nu = atoi(argv[3]), ny = atoi(argv[4]), nsteps = atoi(argv[5]);
    double h = atof(argv[6]);
    fmi2ValueReference vr_surface = (fmi2ValueReference)atoi(argv[7]);
    fmi2ValueReference vr_degree = (fmi2ValueReference)atoi(argv[8]);
    fmi2ValueReference vr_onset = (fmi2ValueReference)atoi(argv[9]);
    fmi2Integer surface = atoi(argv[10]);
    double fault[2] = {atof(argv[11]), atof(argv[12])};
    fmi2ValueReference vr_fault[2] = {vr_degree, vr_onset};

    lib_handle lib = lib_open(library);
    if (lib == NULL) { fprintf(stderr, "cannot load %s: %s\n", library, lib_error()); return 1; }
    LOAD(fmi2InstantiateTYPE *, fmi2Instantiate)
    LOAD(fmi2FreeInstanceTYPE *, fmi2FreeInstance)
    LOAD(fmi2SetupExperimentTYPE *, fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationModeTYPE *, fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationModeTYPE *, fmi2ExitInitializationMode)
    LOAD(fmi2SetRealTYPE *, fmi2SetReal)
    LOAD(fmi2GetRealTYPE *, fmi2GetReal)
    LOAD(fmi2SetIntegerTYPE *, fmi2SetInteger)
    LOAD(fmi2DoStepTYPE *, fmi2DoStep)
    LOAD(fmi2TerminateTYPE *, fmi2Terminate)

    fmi2CallbackFunctions callbacks = {host_logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("host", fmi2CoSimulation, guid, "", &callbacks,
                                      fmi2False, fmi2False);
    if (c == NULL) { fprintf(stderr, "fmi2Instantiate failed\n"); return 1; }

    fmi2ValueReference *vr_u = malloc(sizeof *vr_u * (size_t)nu);
    fmi2ValueReference *vr_y = malloc(sizeof *vr_y * (size_t)ny);
    double *u = malloc(sizeof *u * (size_t)nu), *y = malloc(sizeof *y * (size_t)ny);
    for (int j = 0; j < nu; ++j) vr_u[j] = (fmi2ValueReference)j;
    for (int i = 0; i < ny; ++i) vr_y[i] = (fmi2ValueReference)(nu + i);

    CHECK(fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
    CHECK(fmi2EnterInitializationMode(c));
    CHECK(fmi2SetInteger(c, &vr_surface, 1, &surface));
    CHECK(fmi2SetReal(c, vr_fault, 2, fault));
    CHECK(fmi2ExitInitializationMode(c));

    for (int k = 0; k < nsteps; ++k) {
        double t = k * h;
        double sign = ((k / 25) % 2 == 0) ? 1.0 : -1.0;
        for (int j = 0; j < nu; ++j) u[j] = 0.01 * (j + 1) * sign;
        CHECK(fmi2SetReal(c, vr_u, (size_t)nu, u));
        CHECK(fmi2DoStep(c, t, h, fmi2True));
        CHECK(fmi2GetReal(c, vr_y, (size_t)ny, y));
        printf("%.17g", (k + 1) * h);
        for (int i = 0; i < ny; ++i) printf(" %.17g", y[i]);
        printf("\n");
    }
    CHECK(fmi2Terminate(c));
    fmi2FreeInstance(c);
    free(vr_u); free(vr_y); free(u); free(y);
    lib_close(lib);
    return 0;
}
