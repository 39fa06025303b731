/* Pure-C reference loop: the same model code the FMU runs (vessel.c through the model
 * interface), with no FMI layer and no Python. Prints microseconds per communication step.
 *
 *   bench_model STEP_SIZE N_STEPS
 */
#define _POSIX_C_SOURCE 199309L /* clock_gettime under -std=c99 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "model_interface.h"

static size_t find(const char *name) {
    for (size_t i = 0; i < MODEL.n_variables; i++) {
        if (strcmp(MODEL.variables[i].name, name) == 0) return i;
    }
    fprintf(stderr, "no variable %s\n", name);
    exit(1);
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: bench_model STEP_SIZE N_STEPS\n");
        return 2;
    }
    const double h = atof(argv[1]);
    const long n = atol(argv[2]);
    double *values = calloc(MODEL.n_variables, sizeof(double));
    void *data = calloc(1, MODEL.data_size);
    char msg[256];
    for (size_t i = 0; i < MODEL.n_variables; i++) values[i] = MODEL.variables[i].start;
    if (!values || !data || MODEL.initialize(data, values, msg, sizeof msg) != 0) {
        fprintf(stderr, "initialisation failed: %s\n", msg);
        return 1;
    }
    const size_t tau_u = find("tau_u"), tau_r = find("tau_r"), x = find("x");
    struct timespec t0, t1;
    double t = 0.0, reached;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long i = 0; i < n; i++) {
        values[tau_u] = 5.0 + (double)(i % 3);
        values[tau_r] = (i & 1) ? 5.0 : -5.0;
        if (MODEL.do_step(data, values, t, h, &reached, msg, sizeof msg) != 0) {
            fprintf(stderr, "diverged: %s\n", msg);
            return 1;
        }
        t += h;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    const double us =
        ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / 1e3;
    printf("%.6f %.17g\n", us / (double)n, values[x]); /* x keeps the loop observable */
    free(values);
    free(data);
    return 0;
}
