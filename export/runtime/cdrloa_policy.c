/* CDRLOA policy runtime; see cdrloa_policy.h. Mirrors cdrloa/observation.py operation for
 * operation (same double arithmetic, one cast to float per feature) so that the actions are
 * identical, not merely close. */
#include "cdrloa_policy.h"

#include <math.h>
#include <string.h>

#define PI 3.14159265358979323846
#define TWO_PI (2.0 * PI)

/* The generated network (emx-onnx-cgen): batch 1, raw frames in, Q-values out. */
void CDRLOA_POLICY_NETWORK(const float obs[1][CDRLOA_POLICY_FRAMES][CDRLOA_POLICY_FEATURES],
                           float q_values[1][CDRLOA_POLICY_ACTIONS]);

/* (thrust change sign, rudder sign) per action */
static const double action_table[CDRLOA_POLICY_ACTIONS][2] = CDRLOA_POLICY_ACTION_TABLE;

#if CDRLOA_POLICY_MODE == CDRLOA_POLICY_MODE_PAPER
/* Python's float modulo (result takes the divisor's sign), as cdrloa.geometry.wrap_angle uses. */
static double wrap_angle(double angle) {
    double m = fmod(angle + PI, TWO_PI);
    if (m != 0.0) {
        if (m < 0.0) m += TWO_PI;
    } else {
        m = 0.0; /* +0, as copysign(0, 2 pi) */
    }
    return m - PI;
}
#endif

static void build_frame(const cdrloa_policy_state *s, const double *in, float *frame) {
#if CDRLOA_POLICY_MODE == CDRLOA_POLICY_MODE_PAPER
    /* sensors: sigma, u, v, r, x, y, psi -> frame: sigma, u, v, r, x, y, wrap(psi), taus */
    for (int i = 0; i < 6; i++) frame[i] = (float)in[i];
    frame[6] = (float)wrap_angle(in[6]);
    frame[7] = (float)s->tau_u;
    frame[8] = (float)s->tau_r;
#else
    /* sensors: d, bearing, u, v, r, ranges -> frame: d, sin, cos, u, v, r, taus, ranges / r_d */
    frame[0] = (float)in[0];
    frame[1] = (float)sin(in[1]);
    frame[2] = (float)cos(in[1]);
    frame[3] = (float)in[2];
    frame[4] = (float)in[3];
    frame[5] = (float)in[4];
    frame[6] = (float)s->tau_u;
    frame[7] = (float)s->tau_r;
    for (int k = 0; k < CDRLOA_POLICY_N_BEAMS; k++) {
        frame[8 + k] = (float)(in[5 + k] / CDRLOA_POLICY_SONAR_RANGE);
    }
#endif
}

void cdrloa_policy_reset(cdrloa_policy_state *state) {
    memset(state, 0, sizeof *state);
    state->action = -1;
}

#if CDRLOA_POLICY_MIRROR
static const int mirror_features[CDRLOA_POLICY_FEATURES] = CDRLOA_POLICY_MIRROR_FEATURES;
static const float mirror_signs[CDRLOA_POLICY_FEATURES] = CDRLOA_POLICY_MIRROR_SIGNS;
static const int mirror_actions[CDRLOA_POLICY_ACTIONS] = CDRLOA_POLICY_MIRROR_ACTIONS;

/* A port-starboard symmetric policy: the mean of the network's Q-values at the frames and at
 * their mirror image mapped back, in the float operations of the exported graph (its mirror
 * is a signed permutation, so the products are exact). One network call at a time keeps the
 * stack at one network's temporaries. */
static void symmetrise(const float batch[1][CDRLOA_POLICY_FRAMES][CDRLOA_POLICY_FEATURES],
                       float q[1][CDRLOA_POLICY_ACTIONS]) {
    float mirrored[1][CDRLOA_POLICY_FRAMES][CDRLOA_POLICY_FEATURES];
    float q_mirrored[1][CDRLOA_POLICY_ACTIONS];
    for (int t = 0; t < CDRLOA_POLICY_FRAMES; t++) {
        for (int j = 0; j < CDRLOA_POLICY_FEATURES; j++) {
            mirrored[0][t][j] = mirror_signs[j] * batch[0][t][mirror_features[j]];
        }
    }
    CDRLOA_POLICY_NETWORK(mirrored, q_mirrored);
    for (int a = 0; a < CDRLOA_POLICY_ACTIONS; a++) {
        q[0][a] = 0.5f * (q[0][a] + q_mirrored[0][mirror_actions[a]]);
    }
}
#endif

int cdrloa_policy_evaluate(const float *obs, float *q_values) {
    /* the network takes a batch of one; a copy (a few hundred bytes) keeps the types exact */
    float batch[1][CDRLOA_POLICY_FRAMES][CDRLOA_POLICY_FEATURES];
    float q[1][CDRLOA_POLICY_ACTIONS];
    memcpy(batch[0], obs, sizeof batch[0]);
    CDRLOA_POLICY_NETWORK(batch, q);
#if CDRLOA_POLICY_MIRROR
    symmetrise((const float(*)[CDRLOA_POLICY_FRAMES][CDRLOA_POLICY_FEATURES])batch, q);
#endif
    int best = 0;
    for (int a = 0; a < CDRLOA_POLICY_ACTIONS; a++) {
        q_values[a] = q[0][a];
        if (q[0][a] > q[0][best]) best = a;
    }
    return best;
}

int cdrloa_policy_step(cdrloa_policy_state *state, const double sensors[CDRLOA_POLICY_SENSORS],
                       double *tau_u, double *tau_r) {
    for (int i = 0; i < CDRLOA_POLICY_SENSORS; i++) {
        if (!isfinite(sensors[i])) return CDRLOA_POLICY_BAD_INPUT;
    }
    memmove(state->frames[1], state->frames[0],
            (CDRLOA_POLICY_FRAMES - 1) * sizeof state->frames[0]);
    build_frame(state, sensors, state->frames[0]);

    const int action = cdrloa_policy_evaluate(&state->frames[0][0], state->q_values);
    const double wanted = state->tau_u + action_table[action][0] * CDRLOA_POLICY_DELTA_THRUST;
    double thrust = wanted < CDRLOA_POLICY_THRUST_MIN ? CDRLOA_POLICY_THRUST_MIN : wanted;
    thrust = thrust > CDRLOA_POLICY_THRUST_MAX ? CDRLOA_POLICY_THRUST_MAX : thrust;
    state->saturated = thrust != wanted;
    state->tau_u = thrust;
    state->tau_r = action_table[action][1] * CDRLOA_POLICY_RUDDER_MOMENT;
    state->action = action;
    *tau_u = state->tau_u;
    *tau_r = state->tau_r;
    return action;
}

size_t cdrloa_policy_state_size(void) { return sizeof(cdrloa_policy_state); }
