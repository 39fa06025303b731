/* What a model offers the model-agnostic FMI glue (glue/ sources) and the model-description
 * generator (tools/describe.c). A model provides one `const ModelDefinition MODEL`.
 * Every variable is a Float64 whose value reference equals its index in `variables`.
 *
 * tools/describe.c checks these rules and fails the build when the table breaks one:
 *   - exactly one variable is CAUSALITY_INDEPENDENT (with INITIAL_NONE), and
 *     `time_value_reference` is its value reference;
 *   - parameters and inputs are INITIAL_EXACT; outputs are INITIAL_EXACT or INITIAL_CALCULATED;
 *   - every start value of an INITIAL_EXACT variable lies within [min, max]. */
#ifndef CDRLOA_MODEL_INTERFACE_H
#define CDRLOA_MODEL_INTERFACE_H

#include <stddef.h>

typedef enum {
    CAUSALITY_INDEPENDENT, /* time: read-only */
    CAUSALITY_PARAMETER,   /* fixed: settable before and during initialisation */
    CAUSALITY_INPUT,       /* settable at any time before termination */
    CAUSALITY_OUTPUT       /* settable only when INITIAL_EXACT, and only before the first step */
} Causality;

/* Where a variable's value before the first step comes from (the FMI `initial` attribute).
 * The glue derives from it, with the causality, in which states a variable may be set. */
typedef enum {
    INITIAL_NONE,      /* the independent variable only: no start value */
    INITIAL_EXACT,     /* `start` is the initial value; the importer may set it before the first
                          step (for an output: its start value is the model's initial state) */
    INITIAL_CALCULATED /* computed by the model: no start attribute in the description, never
                          settable; `start` is only what a get reports before the model wrote it */
} Initial;

typedef struct {
    const char *name;
    int kg, m, s, rad; /* SI base-unit exponents */
} UnitInfo;

typedef struct {
    const char *name;
    Causality causality;
    Initial initial;
    const char *unit; /* a UnitInfo name, or NULL when dimensionless */
    double start;
    double min, max; /* inclusive; +-INFINITY when unbounded */
    const char *description;
} VariableInfo;

typedef struct {
    const char *model_name;
    const char *model_identifier;
    const char *instantiation_token; /* FMI 2 guid / FMI 3 instantiationToken */
    const char *description;
    const VariableInfo *variables;
    size_t n_variables;
    const UnitInfo *units;
    size_t n_units;
    /* The CAUSALITY_INDEPENDENT variable: the glue writes the current time there before every
     * get, so the model never has to maintain it. */
    size_t time_value_reference;
    double default_step_size; /* DefaultExperiment stepSize in s */
    double default_stop_time; /* DefaultExperiment stopTime in s; 0 or NaN: no stopTime */
    size_t data_size;         /* bytes of model-private data per instance */

    /* Validates the parameter set, prepares `data` from `values` and writes the initial values
     * of INITIAL_CALCULATED outputs into `values`; 0, or -1 with a reason in msg. */
    int (*initialize)(void *data, double *values, char *msg, size_t msg_len);
    /* Advances outputs in `values` from t to t + h; 0, -1 when the solution diverged (the
     * time of the last good state in *t_reached), or 1 when the step cannot be taken at all
     * (values unchanged); a reason in msg for both. A message left in msg by a successful
     * step (0) is logged as a Warning. */
    int (*do_step)(void *data, double *values, double t, double h, double *t_reached, char *msg,
                   size_t msg_len);
    /* Optional, NULL without direct feedthrough: recomputes the INITIAL_CALCULATED outputs in
     * `values` from the current inputs and parameters; 0, or -1 with a reason in msg. The glue
     * calls it lazily from a get (as Reference-FMUs' calculateValues) when a set, the end of
     * initialisation or a step happened since the last evaluation, so the outputs reflect
     * inputs set at the same communication point. It also runs in Initialization Mode, before
     * `initialize`, so it must check the parameters it reads. describe.c declares these
     * outputs as depending on every input. */
    int (*evaluate)(void *data, double *values, char *msg, size_t msg_len);
} ModelDefinition;

extern const ModelDefinition MODEL;

#endif
