/* Binds an exported CDRLOA policy (the generated network + export/runtime/cdrloa_policy.c) to
 * the model-agnostic FMI glue as a sampled controller.
 *
 * Inputs are the policy's sensor values (cdrloa_policy_config.h lists them); outputs are the
 * commands tau_u, tau_r for the next control interval, plus the chosen action and the
 * Q-values for diagnostics. The sample period is the policy's control interval
 * (DefaultExperiment stepSize). The policy runs inside doStep(t, h) when t is a sample
 * instant (the first doStep after initialisation, then every sample period): it reads the
 * inputs set for t, and its outputs hold the commands for [t, t + period). Shorter steps
 * hold the outputs (zero-order hold) until the next sample instant; a step longer than one
 * period is an Error, since samples would be skipped. A step that does not divide the period
 * (0.3 s for 0.5 s) makes the policy sample late, at the first communication point at or
 * after each sample instant (0.6, 1.2, 1.5 ... s): that is logged once per instance as a
 * Warning (the step still succeeds: masters such as libcosim take one step size for all
 * FMUs, and some runs want exactly that). */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "cdrloa_policy.h"
#include "model_interface.h"

#if CDRLOA_POLICY_ACTIONS != 4
#error "the controller's q_0..q_3 outputs assume the paper's four actions"
#endif

#define INF INFINITY

enum {
    VR_TIME,
    VR_SENSOR0,
    VR_TAU_U = VR_SENSOR0 + CDRLOA_POLICY_SENSORS,
    VR_TAU_R,
    VR_ACTION,
    VR_Q0,
    N_VARIABLES = VR_Q0 + CDRLOA_POLICY_ACTIONS
};

static const UnitInfo units[] = {
    {"s", 0, 0, 1, 0},    {"m", 0, 1, 0, 0},     {"rad", 0, 0, 0, 1}, {"m/s", 0, 1, -1, 0},
    {"rad/s", 0, 0, -1, 1}, {"N", 1, 1, -2, 0}, {"N.m", 1, 2, -2, 0},
};

#define SENSOR_VARIABLE(name, unit, description)                                                  \
    {name, CAUSALITY_INPUT, INITIAL_EXACT, unit, 0.0, -INF, INF, description},
#define OUTPUT(name, unit, start, description)                                                    \
    {name, CAUSALITY_OUTPUT, INITIAL_CALCULATED, unit, start, -INF, INF, description}

static const VariableInfo variables[N_VARIABLES] = {
    {"time", CAUSALITY_INDEPENDENT, INITIAL_NONE, "s", 0.0, -INF, INF, "simulation time"},
    CDRLOA_POLICY_SENSOR_LIST(SENSOR_VARIABLE)
    OUTPUT("tau_u", "N", 0.0, "surge thrust command for the current sample period"),
    OUTPUT("tau_r", "N.m", 0.0, "yaw moment command for the current sample period"),
    OUTPUT("action", NULL, -1.0, "chosen discrete action 0..3 (-1 before the first sample)"),
    OUTPUT("q_0", NULL, 0.0, "Q-value of action 0 at the last sample"),
    OUTPUT("q_1", NULL, 0.0, "Q-value of action 1 at the last sample"),
    OUTPUT("q_2", NULL, 0.0, "Q-value of action 2 at the last sample"),
    OUTPUT("q_3", NULL, 0.0, "Q-value of action 3 at the last sample"),
};

typedef struct {
    cdrloa_policy_state policy;
    double next_sample; /* -INF: the first doStep samples */
    int warned_step;    /* the late-sampling warning was logged (once per instance) */
} Controller;

static void write_outputs(const Controller *c, double *values) {
    values[VR_TAU_U] = c->policy.tau_u;
    values[VR_TAU_R] = c->policy.tau_r;
    values[VR_ACTION] = c->policy.action;
    for (int a = 0; a < CDRLOA_POLICY_ACTIONS; a++) values[VR_Q0 + a] = c->policy.q_values[a];
}

static int initialize(void *data, double *values, char *msg, size_t msg_len) {
    (void)msg;
    (void)msg_len;
    Controller *c = (Controller *)data;
    cdrloa_policy_reset(&c->policy);
    c->next_sample = -INF;
    write_outputs(c, values);
    return 0;
}

static int do_step(void *data, double *values, double t, double h, double *t_reached, char *msg,
                   size_t msg_len) {
    Controller *c = (Controller *)data;
    const double period = CDRLOA_POLICY_CONTROL_INTERVAL;
    const double eps = 1e-9 * fmax(1.0, fabs(t));
    *t_reached = t;
    if (h > period + eps) {
        snprintf(msg, msg_len,
                 "communicationStepSize = %g exceeds the sample period %g s (samples would be "
                 "skipped)",
                 h, period);
        return 1;
    }
    const double per_period = period / h;
    if (!c->warned_step && fabs(per_period - nearbyint(per_period)) > 1e-9 * per_period) {
        c->warned_step = 1; /* the glue logs a message of a successful step as a Warning */
        snprintf(msg, msg_len,
                 "communicationStepSize = %g does not divide the sample period %g s: the "
                 "policy samples late, at the first communication point at or after each "
                 "sample instant; use a step that divides it (e.g. %g)",
                 h, period, period / ceil(per_period));
    }
    if (t < c->next_sample - eps) return 0; /* between samples: hold the outputs */
    double tau_u, tau_r;
    if (cdrloa_policy_step(&c->policy, &values[VR_SENSOR0], &tau_u, &tau_r) < 0) {
        snprintf(msg, msg_len, "a sensor input is not finite"); /* the glue rejects these */
        return 1;
    }
    write_outputs(c, values);
    c->next_sample = (c->next_sample == -INF ? t : c->next_sample) + period;
    if (c->next_sample < t + eps) c->next_sample = t + period; /* re-align after a late step */
    return 0;
}

const ModelDefinition MODEL = {
    .model_name = "CDRLOA.Controller",
    .model_identifier = "Controller",
    .instantiation_token = CDRLOA_POLICY_TOKEN,
    .description = "CDRLOA obstacle-avoidance policy (DQN, exported from ONNX by emx-onnx-cgen) "
                   "as a sampled controller: sensors in, thrust and yaw moment out",
    .variables = variables,
    .n_variables = N_VARIABLES,
    .units = units,
    .n_units = sizeof(units) / sizeof(units[0]),
    .time_value_reference = VR_TIME,
    .default_step_size = CDRLOA_POLICY_CONTROL_INTERVAL,
    .default_stop_time = 0.0,
    .data_size = sizeof(Controller),
    .initialize = initialize,
    .do_step = do_step,
};
