/* Harness over the CDRLOA policy runtime (cdrloa_policy.h), for the host and for a target.
 *
 * Host build (default):
 *     harness [FILE]          FILE (default: stdin) holds recorded episodes, the format
 *                             cdrloa.export.recording.write_episodes_text writes: a line
 *                             `reset` starts an episode, every other line holds the
 *                             CDRLOA_POLICY_SENSORS sensor values of one control step, separated
 *                             by blanks. Prints `action tau_u tau_r` per step (%d %.17g %.17g).
 *                             A line whose sensors are not all finite prints action -1 and the
 *                             commands still in force (cdrloa_policy_step changes nothing).
 *     harness --bench N [FILE]  runs N steps over the same input (cycling, reset where the input
 *                             resets) and prints ns per cdrloa_policy_step and per
 *                             cdrloa_policy_evaluate (CLOCK_MONOTONIC, after a warm-up pass).
 *   Exit status: 0; 2 for a usage error, an unreadable file or a malformed line (a wrong number
 *   of values - a blank line has none - or a value that is not a number), with a message
 *   naming the line.
 *
 * Embedded build (-DCDRLOA_EMBEDDED_EPISODE, with the header cdrloa.export.recording.
 * episode_header wrote given by -include FILE or -DCDRLOA_EPISODE_HEADER='"FILE"'): runs the
 * recording built into the image, compares each action with the recorded one, prints a summary
 * (stdout: semihosting on the target) and returns from main CDRLOA_M4_EXIT_OK (0) when every
 * action matches, CDRLOA_M4_EXIT_MISMATCH (1) when any differs (the count is printed); on QEMU
 * with semihosting that becomes the emulator's exit status. The other codes come from
 * m4/startup.c (cdrloa_m4.h): 3 a fault, 4 a stack overflow; 2 is a bad input (the host build's
 * usage and input errors; the PIL image's lost framing). No file I/O, no timing, no heap use
 * of its own.
 */
#ifndef CDRLOA_EMBEDDED_EPISODE
#define _POSIX_C_SOURCE 200809L /* clock_gettime */
#endif

#include <stdio.h>
#include <stdlib.h>

#include "cdrloa_policy.h"

#ifdef CDRLOA_EMBEDDED_EPISODE

#include "cdrloa_m4.h"

#ifdef CDRLOA_EPISODE_HEADER
#include CDRLOA_EPISODE_HEADER
#endif
#ifndef CDRLOA_EPISODE_STEPS
#error "embedded build: give the episode header with -include FILE or -DCDRLOA_EPISODE_HEADER"
#endif

/* The recording must be of this policy's sensors: a negative array size stops the build. */
typedef char episode_sensor_count_matches_policy
    [sizeof cdrloa_episode_sensors[0] / sizeof(double) == CDRLOA_POLICY_SENSORS ? 1 : -1];

#define MAX_REPORTED 10
#define STRINGIFY_(x) #x
#define STRINGIFY(x) STRINGIFY_(x)

int main(void) {
    static cdrloa_policy_state state;
    int mismatches = 0, k = 0;
    printf("cdrloa harness: %d episode(s), %d steps, %d sensors, network %s\n",
           CDRLOA_EPISODE_EPISODES, CDRLOA_EPISODE_STEPS, CDRLOA_POLICY_SENSORS,
           STRINGIFY(CDRLOA_POLICY_NETWORK));
    for (int e = 0; e < CDRLOA_EPISODE_EPISODES; e++) {
        cdrloa_policy_reset(&state);
        for (int t = 0; t < cdrloa_episode_lengths[e]; t++, k++) {
            double tau_u, tau_r;
            const int action = cdrloa_policy_step(&state, cdrloa_episode_sensors[k], &tau_u,
                                                  &tau_r);
            if (action != cdrloa_episode_actions[k]) {
                if (++mismatches <= MAX_REPORTED) {
                    printf("mismatch: episode %d step %d: action %d, recorded %d\n", e, t, action,
                           cdrloa_episode_actions[k]);
                }
            }
        }
    }
    printf("cdrloa harness: %d of %d actions differ from the recording: %s\n", mismatches, k,
           mismatches ? "FAIL" : "OK");
    return mismatches ? CDRLOA_M4_EXIT_MISMATCH : CDRLOA_M4_EXIT_OK;
}

#else /* host build */

#include <errno.h>
#include <string.h>
#include <time.h>

#define LINE_MAX_CHARS 16384

typedef struct {
    double *sensors; /* rows x CDRLOA_POLICY_SENSORS */
    char *starts;    /* 1 where an episode starts (a `reset` line came before the row) */
    size_t rows, capacity;
} episodes;

/* "harness: SOURCE line N: MESSAGEDETAIL" (source and line when given), exit status 2 */
static void die(const char *source, long line, const char *message, const char *detail) {
    fputs("harness: ", stderr);
    if (source) fprintf(stderr, line > 0 ? "%s " : "%s: ", source);
    if (line > 0) fprintf(stderr, "line %ld: ", line);
    fprintf(stderr, "%s%s\n", message, detail);
    exit(2);
}

/* Parses one data line into `out`; returns NULL or a message (stored in `why`). */
static const char *parse_sensors(char *text, double *out, char *why, size_t why_size) {
    int n = 0;
    char *p = text;
    for (;;) {
        while (*p == ' ' || *p == '\t' || *p == '\r' || *p == '\n') p++;
        if (*p == '\0') break;
        char *end;
        errno = 0;
        const double value = strtod(p, &end);
        char *token_end = p;
        while (*token_end && *token_end != ' ' && *token_end != '\t' && *token_end != '\r' &&
               *token_end != '\n') {
            token_end++;
        }
        if (end != token_end) {
            snprintf(why, why_size, "value %d '%.*s' is not a number", n + 1,
                     (int)(token_end - p > 40 ? 40 : token_end - p), p);
            return why;
        }
        if (n < CDRLOA_POLICY_SENSORS) out[n] = value; /* ERANGE: +-HUGE_VAL or tiny: kept */
        n++;
        p = token_end;
    }
    if (n != CDRLOA_POLICY_SENSORS) {
        snprintf(why, why_size, "expected %d sensor values (or `reset`), found %d",
                 CDRLOA_POLICY_SENSORS, n);
        return why;
    }
    return NULL;
}

/* Calls on_row(row, start, line, ctx) for every data line; dies on a malformed one. */
static void read_episodes(FILE *in, const char *source,
                          void (*on_row)(const double *, int, long, void *), void *ctx) {
    static char line[LINE_MAX_CHARS];
    double row[CDRLOA_POLICY_SENSORS];
    char why[128];
    long number = 0;
    int start = 1; /* the state starts reset: rows before any `reset` continue from there */
    while (fgets(line, sizeof line, in)) {
        number++;
        const size_t len = strlen(line);
        if (len == sizeof line - 1 && line[len - 1] != '\n' && !feof(in)) {
            die(source, number, "line too long", "");
        }
        char *p = line;
        while (*p == ' ' || *p == '\t') p++;
        if (strncmp(p, "reset", 5) == 0 && strspn(p + 5, " \t\r\n") == strlen(p + 5)) {
            start = 1;
            continue;
        }
        const char *error = parse_sensors(p, row, why, sizeof why);
        if (error) die(source, number, error, "");
        on_row(row, start, number, ctx);
        start = 0;
    }
    if (ferror(in)) die(source, 0, "read error: ", strerror(errno));
}

typedef struct {
    cdrloa_policy_state state;
    double tau_u, tau_r; /* the commands in force */
    const char *source;
} run_context;

static void run_row(const double *sensors, int start, long line, void *ctx) {
    run_context *run = ctx;
    if (start) {
        cdrloa_policy_reset(&run->state);
        run->tau_u = run->tau_r = 0.0;
    }
    const int action = cdrloa_policy_step(&run->state, sensors, &run->tau_u, &run->tau_r);
    if (action == CDRLOA_POLICY_BAD_INPUT) {
        fprintf(stderr, "harness: %s line %ld: a sensor value is not finite: action -1, "
                "commands held\n", run->source, line);
    }
    printf("%d %.17g %.17g\n", action, run->tau_u, run->tau_r);
}

static void store_row(const double *sensors, int start, long line, void *ctx) {
    episodes *eps = ctx;
    (void)line;
    if (eps->rows == eps->capacity) {
        eps->capacity = eps->capacity ? 2 * eps->capacity : 256;
        eps->sensors = realloc(eps->sensors, eps->capacity * sizeof(double[CDRLOA_POLICY_SENSORS]));
        eps->starts = realloc(eps->starts, eps->capacity);
        if (!eps->sensors || !eps->starts) die(NULL, 0, "out of memory", "");
    }
    memcpy(eps->sensors + eps->rows * CDRLOA_POLICY_SENSORS, sensors,
           sizeof(double[CDRLOA_POLICY_SENSORS]));
    eps->starts[eps->rows++] = (char)start;
}

static double now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

enum { OBS_FLOATS = CDRLOA_POLICY_FRAMES * CDRLOA_POLICY_FEATURES };

static int bench(long n, const episodes *eps, const char *source) {
    if (eps->rows == 0) die(source, 0, "no steps to benchmark", "");
    static cdrloa_policy_state state;
    double tau_u = 0.0, tau_r = 0.0;
    float q[CDRLOA_POLICY_ACTIONS];
    /* warm-up pass over the input, keeping each step's observation stack for the network */
    float *obs = malloc(eps->rows * sizeof(float[OBS_FLOATS]));
    if (!obs) die(NULL, 0, "out of memory", "");
    for (size_t i = 0; i < eps->rows; i++) {
        if (eps->starts[i]) cdrloa_policy_reset(&state);
        cdrloa_policy_step(&state, eps->sensors + i * CDRLOA_POLICY_SENSORS, &tau_u, &tau_r);
        memcpy(obs + i * OBS_FLOATS, state.frames, sizeof(float[OBS_FLOATS]));
    }
    long checksum = 0;
    cdrloa_policy_reset(&state);
    double t0 = now_ns();
    for (long k = 0, i = 0; k < n; k++) {
        if (eps->starts[i]) cdrloa_policy_reset(&state);
        checksum += cdrloa_policy_step(&state, eps->sensors + i * CDRLOA_POLICY_SENSORS, &tau_u,
                                       &tau_r);
        if ((size_t)++i == eps->rows) i = 0;
    }
    const double step_ns = (now_ns() - t0) / (double)n;
    t0 = now_ns();
    for (long k = 0, i = 0; k < n; k++) {
        checksum += cdrloa_policy_evaluate(obs + i * OBS_FLOATS, q);
        if ((size_t)++i == eps->rows) i = 0;
    }
    const double evaluate_ns = (now_ns() - t0) / (double)n;
    free(obs);
    printf("steps %ld (over %zu recorded steps)\n", n, eps->rows);
    printf("cdrloa_policy_step %.1f ns\n", step_ns);
    printf("cdrloa_policy_evaluate %.1f ns\n", evaluate_ns);
    printf("checksum %ld\n", checksum); /* keeps the calls observable */
    return 0;
}

static void usage(void) {
    fprintf(stderr, "usage: harness [FILE]            replay episodes (FILE or stdin)\n"
                    "       harness --bench N [FILE]  ns per cdrloa_policy_step / _evaluate\n");
    exit(2);
}

int main(int argc, char **argv) {
    long bench_steps = 0;
    int arg = 1;
    if (arg < argc && strcmp(argv[arg], "--bench") == 0) {
        if (arg + 1 >= argc) usage();
        char *end;
        bench_steps = strtol(argv[arg + 1], &end, 10);
        if (*end != '\0' || bench_steps <= 0) die(NULL, 0, "--bench needs N > 0, got ",
                                                  argv[arg + 1]);
        arg += 2;
    }
    if (arg < argc && argv[arg][0] == '-' && argv[arg][1] != '\0') usage();
    if (argc - arg > 1) usage();
    const char *source = arg < argc ? argv[arg] : "-";
    FILE *in = stdin;
    if (strcmp(source, "-") != 0) {
        in = fopen(source, "r");
        if (!in) die(source, 0, "cannot open: ", strerror(errno));
    } else {
        source = "<stdin>";
    }
    if (bench_steps > 0) {
        episodes eps = {0};
        read_episodes(in, source, store_row, &eps);
        const int rc = bench(bench_steps, &eps, source);
        free(eps.sensors);
        free(eps.starts);
        return rc;
    }
    run_context run;
    cdrloa_policy_reset(&run.state);
    run.tau_u = run.tau_r = 0.0;
    run.source = source;
    read_episodes(in, source, run_row, &run);
    if (in != stdin) fclose(in);
    if (fflush(stdout) != 0) die(source, 0, "cannot write the output: ", strerror(errno));
    return 0;
}

#endif
