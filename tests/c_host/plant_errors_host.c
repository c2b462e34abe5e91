/*
 * plant_errors_host.c -- a plain-C FMI 2.0 co-simulation master that drives the
 * plant FMU through its error paths and its FMU-state functions, so that the
 * test can check every status without Python in between (and run it under
 * valgrind to check that no error path reads or leaks memory).
 *
 * Usage:
 *   plant_errors_host LIBRARY GUID NU VR_A11 NSTEPS H
 *
 * Prints one line "<call> <status>" per checked call, and "diverged_at <k>" for
 * the first step k (0-based) of the unstable plant (A[1,1] = +50, u = 0.01)
 * that does not return fmi2OK, or "diverged_at none".  Log messages go to
 * stderr verbatim.  Exit status 0 unless the host itself fails.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "host_common.h"

#define SHOW(label, call) printf("%s %d\n", label, (int)(call))

int main(int argc, char **argv)
{
    if (argc != 7) {
        fprintf(stderr, "usage: %s LIBRARY GUID NU VR_A11 NSTEPS H\n", argv[0]);
        return 2;
    }
    const char *library = argv[1], *guid = argv[2];
    int nu = atoi(argv[3]), nsteps = atoi(argv[5]);
    fmi2ValueReference vr_a11 = (fmi2ValueReference)atoi(argv[4]);
    double h = atof(argv[6]);

    lib_handle lib = lib_open(library);
    if (lib == NULL) { fprintf(stderr, "cannot load %s: %s\n", library, lib_error()); return 1; }
    LOAD(fmi2InstantiateTYPE *, fmi2Instantiate)
    LOAD(fmi2FreeInstanceTYPE *, fmi2FreeInstance)
    LOAD(fmi2SetupExperimentTYPE *, fmi2SetupExperiment)
    LOAD(fmi2EnterInitializationModeTYPE *, fmi2EnterInitializationMode)
    LOAD(fmi2ExitInitializationModeTYPE *, fmi2ExitInitializationMode)
    LOAD(fmi2SetRealTYPE *, fmi2SetReal)
    LOAD(fmi2GetRealTYPE *, fmi2GetReal)
    LOAD(fmi2DoStepTYPE *, fmi2DoStep)
    LOAD(fmi2TerminateTYPE *, fmi2Terminate)
    LOAD(fmi2GetFMUstateTYPE *, fmi2GetFMUstate)
    LOAD(fmi2SetFMUstateTYPE *, fmi2SetFMUstate)
    LOAD(fmi2FreeFMUstateTYPE *, fmi2FreeFMUstate)
    LOAD(fmi2SerializedFMUstateSizeTYPE *, fmi2SerializedFMUstateSize)
    LOAD(fmi2SerializeFMUstateTYPE *, fmi2SerializeFMUstate)
    LOAD(fmi2DeSerializeFMUstateTYPE *, fmi2DeSerializeFMUstate)
    LOAD(fmi2SetTimeTYPE *, fmi2SetTime)

    fmi2CallbackFunctions callbacks = {host_logger, calloc, free, NULL, NULL};
    fmi2Component c = fmi2Instantiate("errors", fmi2CoSimulation, guid, "", &callbacks,
                                      fmi2False, fmi2False); /* errors are logged anyway */
    if (c == NULL) { fprintf(stderr, "fmi2Instantiate failed\n"); return 1; }

    fmi2ValueReference *vr_u = malloc(sizeof *vr_u * (size_t)nu);
    double *u = malloc(sizeof *u * (size_t)nu);
    for (int j = 0; j < nu; ++j) { vr_u[j] = (fmi2ValueReference)j; u[j] = 0.01; }
    double huge = 1e306, fifty = 50.0, x;
    fmi2ValueReference vr_bad = 1000000u;

    SHOW("doStep_instantiated", fmi2DoStep(c, 0.0, h, fmi2True));
    SHOW("setupExperiment", fmi2SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0));
    SHOW("enterInitializationMode", fmi2EnterInitializationMode(c));
    SHOW("doStep_initialization", fmi2DoStep(c, 0.0, h, fmi2True));
    SHOW("setReal_u_out_of_range", fmi2SetReal(c, vr_u, 1, &huge));
    SHOW("setReal_unknown_vr", fmi2SetReal(c, &vr_bad, 1, &fifty));
    SHOW("getReal_unknown_vr", fmi2GetReal(c, &vr_bad, 1, &x));
    SHOW("setReal_A11", fmi2SetReal(c, &vr_a11, 1, &fifty));
    SHOW("exitInitializationMode", fmi2ExitInitializationMode(c));
    SHOW("setReal_A11_after_init", fmi2SetReal(c, &vr_a11, 1, &fifty));
    SHOW("setTime_on_cs", fmi2SetTime(c, 0.0));
    SHOW("setReal_u", fmi2SetReal(c, vr_u, (size_t)nu, u));

    fmi2FMUstate state = NULL;
    SHOW("getFMUstate", fmi2GetFMUstate(c, &state));
    size_t size = 0;
    SHOW("serializedSize", fmi2SerializedFMUstateSize(c, state, &size));
    fmi2Byte *blob = malloc(size);
    SHOW("serialize", fmi2SerializeFMUstate(c, state, blob, size));
    SHOW("deserialize_short", fmi2DeSerializeFMUstate(c, blob, size - 1, &state));
    SHOW("deserialize", fmi2DeSerializeFMUstate(c, blob, size, &state));

    int diverged = -1;
    for (int k = 0; k < nsteps; ++k) {
        if (fmi2DoStep(c, k * h, h, fmi2True) != fmi2OK) { diverged = k; break; }
    }
    if (diverged >= 0) printf("diverged_at %d\n", diverged);
    else printf("diverged_at none\n");
    SHOW("doStep_not_continuing", fmi2DoStep(c, 1e3, h, fmi2True));
    SHOW("setFMUstate", fmi2SetFMUstate(c, state));
    SHOW("doStep_after_restore", fmi2DoStep(c, 0.0, h, fmi2True));
    SHOW("freeFMUstate", fmi2FreeFMUstate(c, &state));
    SHOW("terminate", fmi2Terminate(c));
    SHOW("doStep_terminated", fmi2DoStep(c, h, h, fmi2True));
    SHOW("terminate_twice", fmi2Terminate(c));
    fmi2FreeInstance(c);
    free(blob); free(vr_u); free(u);
    lib_close(lib);
    return 0;
}
