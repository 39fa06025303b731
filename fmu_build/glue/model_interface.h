/* What a model offers the model-agnostic FMI glue (glue/ sources) and the model-description
 * generator (tools/describe.c). A model provides one `const ModelDefinition MODEL`.
 * Every variable is a Float64 whose value reference equals its index in `variables`. */
#ifndef CDRLOA_MODEL_INTERFACE_H
#define CDRLOA_MODEL_INTERFACE_H

#include <stddef.h>

typedef enum {
    CAUSALITY_INDEPENDENT, /* time: read-only */
    CAUSALITY_PARAMETER,   /* fixed: settable before and during initialisation */
    CAUSALITY_INPUT,       /* settable at any time before termination */
    CAUSALITY_OUTPUT       /* start value (initial="exact") settable before initialisation */
} Causality;

typedef struct {
    const char *name;
    int kg, m, s, rad; /* SI base-unit exponents */
} UnitInfo;

typedef struct {
    const char *name;
    Causality causality;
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
    double default_step_size;
    size_t data_size; /* bytes of model-private data per instance */

    /* Validates the parameter set and prepares `data` from `values`; 0 or -1 with msg. */
    int (*initialize)(void *data, const double *values, char *msg, size_t msg_len);
    /* Advances outputs in `values` from t to t + h; 0, -1 when the solution diverged (the
     * time of the last good state in *t_reached), or 1 when the step cannot be taken at all
     * (values unchanged); a reason in msg for both. */
    int (*do_step)(void *data, double *values, double t, double h, double *t_reached, char *msg,
                   size_t msg_len);
} ModelDefinition;

extern const ModelDefinition MODEL;

#endif
