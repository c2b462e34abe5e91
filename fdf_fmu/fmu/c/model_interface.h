/*
 * model_interface.h -- the contract between the plant's model part (plant_model.c,
 * under the generic FMI 2.0 glue fmi2_glue.c) and the data of one linear plant
 *
 *     x' = A x + B_eff(t) u,      y = C x + D u,
 *
 * B_eff(t) = B with column i scaled by (1 - Z) from t >= fault_onset_time
 * (surface damage, seed paper eq. 17: b_i mu_i with mu_i = -Z u_i).
 *
 * The generator (fdf_fmu/fmu/plant.py) writes, per model:
 *   glue_config.h -- what the glue needs: identifier, GUID, sizes (fmi2_glue.h);
 *   config.h  -- the dimensions, the divergence and matrix-entry bounds and the first
 *                value reference of each block (macros below), read off the variable
 *                records of fdf_fmu/fmu/interface_plant.py;
 *   model.c   -- the glue's variable table (glue_variables[]), the nominal matrices,
 *                the inputs' ranges and start values and the signal names as C data
 *                (definitions of the arrays below).
 * Descriptions and units live only in modelDescription.xml.  No free text of the
 * model file is ever written into C: the signal names are validated identifiers.
 */
#ifndef FDF_MODEL_INTERFACE_H
#define FDF_MODEL_INTERFACE_H

#include "config.h"

/* config.h must define:
 *   PLANT_NX, PLANT_NU, PLANT_NY   number of states, inputs, outputs (all >= 1)
 *   PLANT_STATE_BOUND       |x_i| above it (or x_i not finite) is a diverging state
 *   PLANT_MAX_MATRIX_ENTRY  largest |A[i,j]|, |B[i,j]| (their min/max; model files' limit)
 *   PLANT_VR_U, PLANT_VR_Y, PLANT_VR_X, PLANT_VR_DERX, PLANT_VR_X0,
 *   PLANT_VR_FAULT_DEGREE, PLANT_VR_FAULT_ONSET_TIME, PLANT_VR_A, PLANT_VR_B,
 *   PLANT_VR_SENSOR_BIAS, PLANT_VR_FAULT2_DEGREE, PLANT_VR_FAULT2_ONSET_TIME,
 *   PLANT_VR_FAULT_SURFACE, PLANT_VR_FAULT2_SURFACE, PLANT_VR_DELAY_STEPS
 *                           first value reference of each block (layout below)
 *   PLANT_MAX_DELAY_STEPS   largest measurement_delay_steps[j]
 */
#if !defined(PLANT_NX) || !defined(PLANT_NU) || !defined(PLANT_NY) || \
    !defined(PLANT_STATE_BOUND) || !defined(PLANT_MAX_MATRIX_ENTRY) || !defined(PLANT_VR_U) || \
    !defined(PLANT_VR_FAULT_SURFACE)
#error "config.h must define PLANT_NX, PLANT_NU, PLANT_NY, PLANT_STATE_BOUND, PLANT_MAX_MATRIX_ENTRY and the PLANT_VR_* blocks"
#endif
#if PLANT_NX < 1 || PLANT_NU < 1 || PLANT_NY < 1
#error "the plant needs at least one state, one input and one output"
#endif

/* Nominal matrices, row-major: M[i][j] is element i*cols + j.  A and B are the
 * start values of the parameters A[i,j], B[i,j]; C and D are constants. */
extern const double plant_A[PLANT_NX * PLANT_NX];
extern const double plant_B[PLANT_NX * PLANT_NU];
extern const double plant_C[PLANT_NY * PLANT_NX];
extern const double plant_D[PLANT_NY * PLANT_NU];

/* Plausible range of each input (modelDescription min/max; +-HUGE_VAL = unbounded)
 * and its start value; names of the states and inputs (identifiers), for messages. */
extern const double plant_u_min[PLANT_NU];
extern const double plant_u_max[PLANT_NU];
extern const double plant_u_start[PLANT_NU];

/* Start values of the fault parameters (modelDescription.xml): no fault unless the FMU
 * was generated to fly one scenario. */
extern const int plant_fault_surface_start;
extern const double plant_fault_degree_start;
extern const double plant_fault_onset_start;
extern const int plant_fault2_surface_start;
extern const double plant_fault2_degree_start;
extern const double plant_fault2_onset_start;
extern const int plant_delay_steps_start[];
extern const char *const plant_state_names[PLANT_NX];
extern const char *const plant_input_names[PLANT_NU];

/* Value-reference layout of the fmi2Real variables (contiguous blocks, in the
 * order of <ModelVariables>, so value reference = variable index - 1):
 *   u[1..NU]        inputs                         causality input
 *   y[1..NY]        outputs  y = C x + D u         causality output
 *   x[1..NX]        states                         local, continuous
 *   der(x[1..NX])   state derivatives              local, continuous
 *   x0[1..NX]       initial state                  parameter, fixed
 *   fault_degree    Z in [0, 1]                    parameter, tunable
 *   fault_onset_time                               parameter, tunable
 *   A[1..NX,1..NX]  row-major                      parameter, fixed
 *   B[1..NX,1..NU]  row-major                      parameter, fixed
 *   sensor_bias[1..NY]  added to the outputs       parameter, fixed
 *   fault2_degree, fault2_onset_time  second fault parameter, tunable
 * and the fmi2Integers:
 *   fault_surface   0 = none, 1..NU = damaged input  parameter, tunable
 *   fault2_surface  second damaged input (0 = none)  parameter, tunable
 *   measurement_delay_steps[1..NY]  output delays   parameter, fixed
 */
/* The model part addresses the blocks by range (vr < PLANT_VR_Y is an input, ...), so the
 * blocks must be contiguous and in this order: checked at compile time. */
#define PLANT_VR_REAL_END         (PLANT_VR_FAULT2_ONSET_TIME + 1)
#define PLANT_VR_INTEGER_END      (PLANT_VR_DELAY_STEPS + PLANT_NY)
#if PLANT_VR_U != 0 || PLANT_VR_Y != PLANT_VR_U + PLANT_NU || \
    PLANT_VR_X != PLANT_VR_Y + PLANT_NY || PLANT_VR_DERX != PLANT_VR_X + PLANT_NX || \
    PLANT_VR_X0 != PLANT_VR_DERX + PLANT_NX || PLANT_VR_FAULT_DEGREE != PLANT_VR_X0 + PLANT_NX || \
    PLANT_VR_FAULT_ONSET_TIME != PLANT_VR_FAULT_DEGREE + 1 || \
    PLANT_VR_A != PLANT_VR_FAULT_ONSET_TIME + 1 || PLANT_VR_B != PLANT_VR_A + PLANT_NX * PLANT_NX || \
    PLANT_VR_SENSOR_BIAS != PLANT_VR_B + PLANT_NX * PLANT_NU || \
    PLANT_VR_FAULT2_DEGREE != PLANT_VR_SENSOR_BIAS + PLANT_NY || \
    PLANT_VR_FAULT2_ONSET_TIME != PLANT_VR_FAULT2_DEGREE + 1 || \
    PLANT_VR_FAULT_SURFACE != PLANT_VR_REAL_END || PLANT_VR_FAULT2_SURFACE != PLANT_VR_FAULT_SURFACE + 1 || \
    PLANT_VR_DELAY_STEPS != PLANT_VR_FAULT2_SURFACE + 1 || PLANT_MAX_DELAY_STEPS < 1
#error "config.h: the value-reference blocks are not contiguous in the order of the layout above"
#endif

#endif /* FDF_MODEL_INTERFACE_H */
