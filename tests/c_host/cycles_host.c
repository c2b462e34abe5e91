/*
 * cycles_host.c -- a plain-C FMI 2.0 co-simulation master that runs the plant
 * FMU through whole life cycles, for memory checkers (valgrind memcheck, ASan,
 * UBSan): every allocation the FMU makes must be freed by the end of a cycle,
 * and no call may read uninitialised or foreign memory.
 *
 * Usage:
 *   cycles_host LIBRARY GUID NU NY NCYCLES NSTEPS H VR_FAULT_SURFACE
 *               VR_FAULT_DEGREE VR_FAULT_ONSET SURFACE DEGREE ONSET
 *
 * One cycle: fmi2Instantiate, setup, initialization with the fault parameters,
 * NSTEPS steps of size H with the inputs of plant_host.c
 *   u_j = 0.01 (j + 1) (-1)^(k / 25),
 * an FMU-state round trip at step NSTEPS / 2 (fmi2GetFMUstate, fmi2SerializedFMUstateSize,
 * fmi2SerializeFMUstate, fmi2FreeFMUstate, fmi2DeSerializeFMUstate), then after the
 * last step fmi2SetFMUstate of the deserialized state and the second half again,
 * fmi2FreeFMUstate, fmi2Terminate, fmi2FreeInstance.  The library is loaded once.
 *
 * Prints per cycle "cycle <c> rollback_identical <0|1> y <y_1> ... <y_NY>", the
 * outputs after the last step (%.17g); rollback_identical says whether the replay
 * from the restored state reproduced the first run's outputs bit for bit.
 * Exit status 0 on success, 1 on any FMI error (the reason on stderr).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "host_common.h"

int main(int argc, char **argv)
{
    if (argc != 14) {
        fprintf(stderr, "usage: %s LIBRARY GUID NU NY NCYCLES NSTEPS H VR_FAULT_SURFACE "
                "VR_FAULT_DEGREE VR_FAULT_ONSET SURFACE DEGREE ONSET\n", argv[0]);
        return 2;
    }
    const char *library = argv[1], *guid = argv[2];
    int nu = atoi(argv[3]), ny = atoi(argv[4]), ncycles = atoi(argv[5]), nsteps = atoi(argv[6]);
    double h = atof(argv[7]);
    fmi2ValueReference vr_surface = (fmi2ValueReference)atoi(argv[8]);
    fmi2ValueReference vr_fault[2] = {(fmi2ValueReference)atoi(argv[9]),
                                      (fmi2ValueReference)atoi(argv[10])};
    fmi2Integer surface = atoi(argv[11]);
    double fault[2] = {atof(argv[12]), atof(argv[13])};
    int half = nsteps / 2;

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
    LOAD(fmi2GetFMUstateTYPE *, fmi2GetFMUstate)
    LOAD(fmi2SetFMUstateTYPE *, fmi2SetFMUstate)
    LOAD(fmi2FreeFMUstateTYPE *, fmi2FreeFMUstate)
    LOAD(fmi2SerializedFMUstateSizeTYPE *, fmi2SerializedFMUstateSize)
    LOAD(fmi2SerializeFMUstateTYPE *, fmi2SerializeFMUstate)
    LOAD(fmi2DeSerializeFMUstateTYPE *, fmi2DeSerializeFMUstate)

    fmi2CallbackFunctions callbacks = {host_logger, calloc, free, NULL, NULL};
    fmi2ValueReference *vr_u = malloc(sizeof *vr_u * (size_t)nu);
    fmi2ValueReference *vr_y = malloc(sizeof *vr_y * (size_t)ny);
    double *u = malloc(sizeof *u * (size_t)nu);
    /* outputs of the first run and of the replay, per step of the second half */
    double *first = malloc(sizeof *first * (size_t)ny * (size_t)(nsteps - half));
    double *replay = malloc(sizeof *replay * (size_t)ny * (size_t)(nsteps - half));
    if (!vr_u || !vr_y || !u || !first || !replay) { fprintf(stderr, "out of memory\n"); return 1; }
    for (int j = 0; j < nu; ++j) vr_u[j] = (fmi2ValueReference)j;
    for (int i = 0; i < ny; ++i) vr_y[i] = (fmi2ValueReference)(nu + i);

    for (int cycle = 0; cycle < ncycles; ++cycle) {
        fmi2FMUstate state = NULL, restored = NULL;
        fmi2Byte *blob = NULL;
        size_t size = 0;
        fmi2Component c = fmi2Instantiate("cycles", fmi2CoSimulation, guid, "", &callbacks,
                                          fmi2False, fmi2False);
        if (c == NULL) { fprintf(stderr, "fmi2Instantiate failed\n"); return 1; }
        CHECK(fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
        CHECK(fmi2EnterInitializationMode(c));
        CHECK(fmi2SetInteger(c, &vr_surface, 1, &surface));
        CHECK(fmi2SetReal(c, vr_fault, 2, fault));
        CHECK(fmi2ExitInitializationMode(c));

        for (int pass = 0; pass < 2; ++pass) {
            int k0 = pass == 0 ? 0 : half;
            double *out = pass == 0 ? first : replay;
            if (pass == 1) CHECK(fmi2SetFMUstate(c, restored));
            for (int k = k0; k < nsteps; ++k) {
                double sign = ((k / 25) % 2 == 0) ? 1.0 : -1.0;
                if (pass == 0 && k == half) {
                    /* the round trip through bytes, then a fresh state from them */
                    CHECK(fmi2GetFMUstate(c, &state));
                    CHECK(fmi2SerializedFMUstateSize(c, state, &size));
                    blob = malloc(size);
                    if (blob == NULL) { fprintf(stderr, "out of memory\n"); return 1; }
                    CHECK(fmi2SerializeFMUstate(c, state, blob, size));
                    CHECK(fmi2FreeFMUstate(c, &state));
                    CHECK(fmi2DeSerializeFMUstate(c, blob, size, &restored));
                    free(blob);
                }
                for (int j = 0; j < nu; ++j) u[j] = 0.01 * (j + 1) * sign;
                CHECK(fmi2SetReal(c, vr_u, (size_t)nu, u));
                CHECK(fmi2DoStep(c, k * h, h, fmi2True));
                if (k >= half) CHECK(fmi2GetReal(c, vr_y, (size_t)ny, out + (size_t)(k - half) * ny));
            }
        }
        CHECK(fmi2FreeFMUstate(c, &restored));
        CHECK(fmi2Terminate(c));
        fmi2FreeInstance(c);

        printf("cycle %d rollback_identical %d y", cycle,
               memcmp(first, replay, sizeof *first * (size_t)ny * (size_t)(nsteps - half)) == 0);
        for (int i = 0; i < ny; ++i) printf(" %.17g", first[(size_t)(nsteps - half - 1) * ny + i]);
        printf("\n");
    }
    free(vr_u); free(vr_y); free(u); free(first); free(replay);
    lib_close(lib);
    return 0;
}
