#include "glue.h"

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#define MSG_LEN 512

const char *const GLUE_LOG_CATEGORIES[N_LOG_CATEGORIES] = {
    [LOG_STATUS_WARNING] = "logStatusWarning", [LOG_STATUS_DISCARD] = "logStatusDiscard",
    [LOG_STATUS_ERROR] = "logStatusError",     [LOG_STATUS_FATAL] = "logStatusFatal",
    [LOG_ALL] = "logAll",
};

/* The call-sequence table of both FMI versions (after the MASK_ tables of
 * modelica/Reference-FMUs): the states in which each call is legal. */
static const unsigned ALLOWED_STATES[N_CALLS] = {
    [CALL_SET_DEBUG_LOGGING] = ANY_STATE,
    [CALL_SETUP_EXPERIMENT] = STATE_INSTANTIATED,
    [CALL_ENTER_INITIALIZATION] = STATE_INSTANTIATED,
    [CALL_EXIT_INITIALIZATION] = STATE_INITIALIZATION,
    [CALL_SET_VALUES] = STATE_INSTANTIATED | STATE_INITIALIZATION | STATE_STEP,
    [CALL_GET_VALUES] = STATE_INITIALIZATION | STATE_STEP | STATE_TERMINATED,
    [CALL_DO_STEP] = STATE_STEP,
    [CALL_TERMINATE] = STATE_STEP,
    [CALL_RESET] = ANY_STATE,
    [CALL_GET_STATUS] = STATE_STEP | STATE_TERMINATED,
    [CALL_GET_DIMENSIONS] = ANY_STATE,
};

static const char *state_name(GlueState s) {
    switch (s) {
    case STATE_INSTANTIATED: return "Instantiated";
    case STATE_INITIALIZATION: return "InitializationMode";
    case STATE_STEP: return "StepMode";
    case STATE_TERMINATED: return "Terminated";
    }
    return "unknown";
}

static const char *category_of(GlueStatus status) {
    switch (status) {
    case GLUE_OK: return GLUE_LOG_CATEGORIES[LOG_ALL];
    case GLUE_WARNING: return GLUE_LOG_CATEGORIES[LOG_STATUS_WARNING];
    case GLUE_DISCARD: return GLUE_LOG_CATEGORIES[LOG_STATUS_DISCARD];
    case GLUE_ERROR: return GLUE_LOG_CATEGORIES[LOG_STATUS_ERROR];
    case GLUE_FATAL: return GLUE_LOG_CATEGORIES[LOG_STATUS_FATAL];
    }
    return GLUE_LOG_CATEGORIES[LOG_ALL];
}

void glue_log(const GlueInstance *inst, GlueStatus status, const char *fmt, ...) {
    /* problems are always reported; routine messages only with logging on */
    if (!inst || !inst->log || (status == GLUE_OK && !inst->logging_on)) {
        return;
    }
    char msg[MSG_LEN];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    inst->log(inst, status, category_of(status), msg);
}

static void reset_values(GlueInstance *inst) {
    for (size_t i = 0; i < MODEL.n_variables; i++) {
        inst->values[i] = MODEL.variables[i].start;
    }
    inst->time = 0.0;
    inst->start_time = 0.0;
    inst->terminated = 0;
    inst->outputs_stale = 1;
    inst->state = STATE_INSTANTIATED;
}

GlueInstance *glue_instantiate(const char *fn, const char *name, const char *token,
                               int logging_on, GlueLogFn log, const void *env,
                               const void *callbacks, GlueGenericFn log_message,
                               GlueAllocFn alloc, GlueFreeFn free_fn) {
    /* a stack instance lets us log before anything is allocated */
    GlueInstance probe = {0};
    probe.name = (char *)(name ? name : "?");
    probe.log = log;
    probe.env = env;
    probe.callbacks = callbacks;
    probe.log_message = log_message;
    if (!name || !*name) {
        glue_log(&probe, GLUE_ERROR, "%s: instanceName must be a non-empty string", fn);
        return NULL;
    }
    if (!token || strcmp(token, MODEL.instantiation_token) != 0) {
        glue_log(&probe, GLUE_ERROR, "%s: instantiation token '%s' does not match %s's '%s'", fn,
                 token ? token : "(null)", MODEL.model_identifier, MODEL.instantiation_token);
        return NULL;
    }
    GlueInstance *inst = alloc(1, sizeof *inst);
    char *name_copy = alloc(strlen(name) + 1, 1);
    double *values = alloc(MODEL.n_variables, sizeof(double));
    void *data = alloc(1, MODEL.data_size ? MODEL.data_size : 1); /* calloc(1, 0) may be NULL */
    if (!inst || !name_copy || !values || !data) {
        glue_log(&probe, GLUE_ERROR, "%s: out of memory", fn);
        if (inst) free_fn(inst);
        if (name_copy) free_fn(name_copy);
        if (values) free_fn(values);
        if (data) free_fn(data);
        return NULL;
    }
    memcpy(name_copy, name, strlen(name) + 1);
    *inst = probe;
    inst->name = name_copy;
    inst->values = values;
    inst->data = data;
    inst->free_fn = free_fn;
    inst->logging_on = logging_on;
    reset_values(inst);
    return inst;
}

void glue_free(GlueInstance *inst) {
    if (!inst) {
        return;
    }
    GlueFreeFn free_fn = inst->free_fn;
    free_fn(inst->data);
    free_fn(inst->values);
    free_fn(inst->name);
    free_fn(inst);
}

GlueStatus glue_check_call(const GlueInstance *inst, const char *fn, GlueCall call) {
    if (!inst) {
        return GLUE_ERROR; /* nobody to log to */
    }
    if (!(inst->state & ALLOWED_STATES[call])) {
        glue_log(inst, GLUE_ERROR, "%s must not be called in state %s", fn,
                 state_name(inst->state));
        return GLUE_ERROR;
    }
    return GLUE_OK;
}

GlueStatus glue_unsupported(const GlueInstance *inst, const char *fn) {
    glue_log(inst, GLUE_ERROR, "%s is not supported by %s", fn, MODEL.model_identifier);
    return GLUE_ERROR;
}

static int is_known_category(const char *category) {
    for (size_t k = 0; category && k < N_LOG_CATEGORIES; k++) {
        if (strcmp(category, GLUE_LOG_CATEGORIES[k]) == 0) {
            return 1;
        }
    }
    return 0;
}

GlueStatus glue_set_debug_logging(GlueInstance *inst, const char *fn, int logging_on,
                                  size_t n_categories, const char *const categories[]) {
    if (glue_check_call(inst, fn, CALL_SET_DEBUG_LOGGING)) {
        return GLUE_ERROR;
    }
    for (size_t i = 0; i < n_categories; i++) {
        const char *category = categories ? categories[i] : NULL;
        if (!is_known_category(category)) {
            glue_log(inst, GLUE_ERROR, "%s: unknown log category '%s'", fn,
                     category ? category : "(null)");
            return GLUE_ERROR;
        }
    }
    inst->logging_on = logging_on ? 1 : 0;
    return GLUE_OK;
}

GlueStatus glue_check_experiment(const GlueInstance *inst, const char *fn, int tolerance_defined,
                                 double tolerance, double start_time, int stop_time_defined,
                                 double stop_time) {
    if (!isfinite(start_time)) {
        glue_log(inst, GLUE_ERROR, "%s: startTime = %g is not finite", fn, start_time);
        return GLUE_ERROR;
    }
    if (tolerance_defined && !isfinite(tolerance)) {
        glue_log(inst, GLUE_ERROR, "%s: tolerance = %g is not finite", fn, tolerance);
        return GLUE_ERROR;
    }
    if (tolerance_defined && tolerance < 0.0) {
        glue_log(inst, GLUE_ERROR, "%s: tolerance = %g must not be negative", fn, tolerance);
        return GLUE_ERROR;
    }
    if (stop_time_defined && !isfinite(stop_time)) {
        glue_log(inst, GLUE_ERROR, "%s: stopTime = %g is not finite", fn, stop_time);
        return GLUE_ERROR;
    }
    if (stop_time_defined && stop_time < start_time) {
        glue_log(inst, GLUE_ERROR, "%s: stopTime = %.17g is before startTime = %.17g", fn,
                 stop_time, start_time);
        return GLUE_ERROR;
    }
    return GLUE_OK;
}

/* The states in which this variable may be set: the model computes calculated outputs, and
 * exact start values (parameters, initial states) are fixed once the first step is taken. */
static unsigned settable_in(const VariableInfo *var) {
    if (var->causality == CAUSALITY_INDEPENDENT || var->initial != INITIAL_EXACT) {
        return 0;
    }
    if (var->causality == CAUSALITY_INPUT) {
        return STATE_INSTANTIATED | STATE_INITIALIZATION | STATE_STEP;
    }
    return STATE_INSTANTIATED | STATE_INITIALIZATION;
}

static GlueStatus check_settable(const GlueInstance *inst, const char *fn, unsigned int vr) {
    const VariableInfo *var = &MODEL.variables[vr];
    if (var->initial == INITIAL_CALCULATED) {
        glue_log(inst, GLUE_ERROR, "%s: %s (value reference %u) is calculated by %s and cannot"
                 " be set", fn, var->name, vr, MODEL.model_identifier);
        return GLUE_ERROR;
    }
    if (!(settable_in(var) & inst->state)) {
        glue_log(inst, GLUE_ERROR, "%s: %s (value reference %u) cannot be set in state %s", fn,
                 var->name, vr, state_name(inst->state));
        return GLUE_ERROR;
    }
    return GLUE_OK;
}

static GlueStatus check_vr(const GlueInstance *inst, const char *fn, unsigned int vr) {
    if (vr >= MODEL.n_variables) {
        glue_log(inst, GLUE_ERROR, "%s: unknown value reference %u (%s has 0..%zu)", fn, vr,
                 MODEL.model_identifier, MODEL.n_variables - 1);
        return GLUE_ERROR;
    }
    return GLUE_OK;
}

GlueStatus glue_set_float64(GlueInstance *inst, const char *fn, const unsigned int vr[],
                            size_t n, const double values[]) {
    if (glue_check_call(inst, fn, CALL_SET_VALUES)) {
        return GLUE_ERROR;
    }
    if (n > 0 && (!vr || !values)) {
        glue_log(inst, GLUE_ERROR, "%s: NULL value reference or value array", fn);
        return GLUE_ERROR;
    }
    /* validate everything first so a rejected call changes nothing */
    for (size_t i = 0; i < n; i++) {
        if (check_vr(inst, fn, vr[i]) || check_settable(inst, fn, vr[i])) {
            return GLUE_ERROR;
        }
        const VariableInfo *var = &MODEL.variables[vr[i]];
        if (!isfinite(values[i])) {
            glue_log(inst, GLUE_ERROR, "%s: %s = %g is not a finite number", fn, var->name,
                     values[i]);
            return GLUE_ERROR;
        }
        if (values[i] < var->min || values[i] > var->max) {
            glue_log(inst, GLUE_ERROR, "%s: %s = %g is out of range [%g, %g]", fn, var->name,
                     values[i], var->min, var->max);
            return GLUE_ERROR;
        }
    }
    for (size_t i = 0; i < n; i++) {
        inst->values[vr[i]] = values[i];
    }
    if (n > 0) {
        inst->outputs_stale = 1;
    }
    return GLUE_OK;
}

static int reads_an_output(const unsigned int vr[], size_t n) {
    for (size_t i = 0; i < n; i++) {
        if (MODEL.variables[vr[i]].causality == CAUSALITY_OUTPUT) {
            return 1;
        }
    }
    return 0;
}

/* Direct feedthrough: outputs computed from the inputs and parameters as they are now, once
 * per change, only when someone reads them. */
static GlueStatus refresh_outputs(GlueInstance *inst, const char *fn) {
    if (!MODEL.evaluate || !inst->outputs_stale) {
        return GLUE_OK;
    }
    char msg[MSG_LEN] = "";
    if (MODEL.evaluate(inst->data, inst->values, msg, sizeof msg) != 0) {
        glue_log(inst, GLUE_ERROR, "%s: cannot compute the outputs: %s", fn, msg);
        return GLUE_ERROR;
    }
    inst->outputs_stale = 0;
    return GLUE_OK;
}

GlueStatus glue_get_float64(GlueInstance *inst, const char *fn, const unsigned int vr[],
                            size_t n, double values[]) {
    if (glue_check_call(inst, fn, CALL_GET_VALUES)) {
        return GLUE_ERROR;
    }
    if (n > 0 && (!vr || !values)) {
        glue_log(inst, GLUE_ERROR, "%s: NULL value reference or value array", fn);
        return GLUE_ERROR;
    }
    for (size_t i = 0; i < n; i++) {
        if (check_vr(inst, fn, vr[i])) {
            return GLUE_ERROR;
        }
    }
    if (reads_an_output(vr, n) && refresh_outputs(inst, fn)) {
        return GLUE_ERROR;
    }
    inst->values[MODEL.time_value_reference] = inst->time;
    for (size_t i = 0; i < n; i++) {
        values[i] = inst->values[vr[i]];
    }
    return GLUE_OK;
}

GlueStatus glue_enter_initialization(GlueInstance *inst, const char *fn, double start_time) {
    if (glue_check_call(inst, fn, CALL_ENTER_INITIALIZATION)) {
        return GLUE_ERROR;
    }
    if (!isfinite(start_time)) {
        glue_log(inst, GLUE_ERROR, "%s: startTime = %g is not finite", fn, start_time);
        return GLUE_ERROR;
    }
    inst->start_time = start_time;
    inst->time = start_time;
    inst->state = STATE_INITIALIZATION;
    return GLUE_OK;
}

GlueStatus glue_exit_initialization(GlueInstance *inst, const char *fn) {
    if (glue_check_call(inst, fn, CALL_EXIT_INITIALIZATION)) {
        return GLUE_ERROR;
    }
    char msg[MSG_LEN] = "";
    if (MODEL.initialize(inst->data, inst->values, msg, sizeof msg) != 0) {
        glue_log(inst, GLUE_ERROR, "%s: invalid parameters: %s", fn, msg);
        return GLUE_ERROR;
    }
    inst->outputs_stale = 1;
    inst->state = STATE_STEP;
    return GLUE_OK;
}

GlueStatus glue_do_step(GlueInstance *inst, const char *fn, double t, double h) {
    if (glue_check_call(inst, fn, CALL_DO_STEP)) {
        return GLUE_ERROR;
    }
    if (inst->terminated) {
        glue_log(inst, GLUE_ERROR, "%s: the simulation stopped at t = %.9g after diverging;"
                 " reset or free the instance", fn, inst->time);
        return GLUE_ERROR;
    }
    if (!isfinite(h) || h <= 0.0) {
        glue_log(inst, GLUE_ERROR, "%s: communicationStepSize = %g must be positive and finite",
                 fn, h);
        return GLUE_ERROR;
    }
    if (!isfinite(t) || fabs(t - inst->time) > 1e-9 * fmax(1.0, fabs(inst->time))) {
        glue_log(inst, GLUE_ERROR,
                 "%s: currentCommunicationPoint = %.17g does not match the FMU's time %.17g", fn,
                 t, inst->time);
        return GLUE_ERROR;
    }
    /* the new time t + h must exist as a double and lie after the current one: near the top
     * of the double range it overflows, and wherever the spacing of doubles exceeds 2 h it
     * rounds back to t, so the time would stand still while the model integrated h */
    const double t_end = t + h;
    if (!isfinite(t_end)) {
        glue_log(inst, GLUE_ERROR,
                 "%s: currentCommunicationPoint + communicationStepSize = %.17g + %g is not"
                 " finite", fn, t, h);
        return GLUE_ERROR;
    }
    if (!(t_end > t) || !(t_end > inst->time)) {
        glue_log(inst, GLUE_ERROR,
                 "%s: the step is below the time resolution at t = %.17g:"
                 " currentCommunicationPoint = %.17g plus communicationStepSize = %g is %.17g,"
                 " not after the FMU's time (doubles there are %g s apart)",
                 fn, inst->time, t, h, t_end, nextafter(inst->time, INFINITY) - inst->time);
        return GLUE_ERROR;
    }
    char msg[MSG_LEN] = "";
    double t_reached = inst->time;
    const int rc = MODEL.do_step(inst->data, inst->values, inst->time, h, &t_reached, msg,
                                 sizeof msg);
    inst->outputs_stale = 1; /* outputs may depend on the state the step moved */
    if (rc > 0) {
        glue_log(inst, GLUE_ERROR, "%s: %s", fn, msg);
        return GLUE_ERROR;
    }
    if (rc < 0) {
        inst->time = t_reached;
        inst->terminated = 1;
        glue_log(inst, GLUE_DISCARD, "%s: %s", fn, msg);
        return GLUE_DISCARD;
    }
    if (msg[0]) { /* a successful step with a message: a warning for the master's log */
        glue_log(inst, GLUE_WARNING, "%s: %s", fn, msg);
    }
    inst->time = t + h;
    return GLUE_OK;
}

GlueStatus glue_terminate(GlueInstance *inst, const char *fn) {
    if (glue_check_call(inst, fn, CALL_TERMINATE)) {
        return GLUE_ERROR;
    }
    inst->state = STATE_TERMINATED;
    return GLUE_OK;
}

GlueStatus glue_reset(GlueInstance *inst, const char *fn) {
    if (glue_check_call(inst, fn, CALL_RESET)) {
        return GLUE_ERROR;
    }
    reset_values(inst);
    return GLUE_OK;
}
