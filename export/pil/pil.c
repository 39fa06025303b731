/* Processor-in-the-loop firmware: the exported policy on the emulated Cortex-M4F (QEMU
 * mps2-an386), one request per control step from a host that runs the plant.
 *
 * Channel: semihosting (SYS_READ / SYS_WRITE, QEMU -semihosting-config target=native) on the
 * host files /dev/stdin and /dev/stdout: QEMU's own standard input and output, so the host
 * talks to the target over two pipes, a whole message per system call. Text (a fault, a lost
 * framing) goes to the semihosting console (SYS_WRITE0: QEMU's stderr), never to the
 * protocol stream. When the host closes QEMU's stdin between two messages the firmware exits
 * 0, so QEMU never outlives its host's pipe.
 *
 * Protocol (version 1; export/README.md, "Processor-in-the-loop", is the reference): every
 * message, both ways, is an 8-byte header - u8 magic 0xC7, u8 type, u16 count, u32 length of
 * the payload that follows - then the payload; all integers little-endian, every sensor value
 * and command an IEEE-754 binary64 bit pattern (the target sees exactly the host's doubles).
 *   'H' hello          -> 'h' + the image's description (sizes, lanes, policy hash, timer)
 *   'R' reset n lanes  -> 'r'          payload n x u16 lane
 *   'S' step n lanes   -> 's' + n x {i32 action, u32 instructions, f64 tau_u, f64 tau_r}
 *                         payload n x {u16 lane, u16 flags (bit 0: reset the lane first),
 *                         u32 0, f64 sensors[CDRLOA_POLICY_SENSORS]}
 *   'C' calibrate      -> 'c' + {u32 iterations, u32 instructions}: a loop of exactly 2 x
 *                         iterations instructions timed like a step (checks the scale)
 *   'Q' quit           -> 'q', then exit 0
 *   any error          -> 'e' (count = error code, payload = ASCII message); the message is
 *                         not applied (no record of it), the session goes on - except a bad
 *                         magic byte: framing lost, exit 2 after the reply.
 * Lanes are independent cdrloa_policy_states (CDRLOA_PIL_LANES of them, compile time), so a
 * host can interleave a batch of episodes; records of one message run in order.
 *
 * Cost: SysTick, clocked by the AN386's 25 MHz system clock, is read around each
 * cdrloa_policy_step. Under QEMU's -icount shift=0 the virtual clock advances 1 ns per
 * executed instruction, so one tick is 40 instructions: `instructions` = ticks x 40 counts
 * guest instructions (resolution 40), not cycles; without -icount shift=0 it means nothing.
 *
 * Exit codes (cdrloa_m4.h): 0 the host quit or closed the channel; 2 framing lost or a message
 * truncated by end of input; 3 a fault; 4 the stack overflowed (checked after every message).
 *
 * Test-only hooks (never in an image used for validation; the hello reply flags them):
 * -DCDRLOA_PIL_TEST_FLIP_STEP=N reports another action for the N-th step record of the
 * session (1-based); -DCDRLOA_PIL_TEST_FAULT_STEP=N executes an undefined instruction there;
 * -DCDRLOA_PIL_TEST_HANG_STEP=N loops forever there. */
#include <stdint.h>
#include <string.h>

#include "cdrloa_m4.h"
#include "cdrloa_policy.h"

#ifndef CDRLOA_PIL_LANES
#define CDRLOA_PIL_LANES 64
#endif
#if CDRLOA_PIL_LANES < 1 || CDRLOA_PIL_LANES > 4096
#error "CDRLOA_PIL_LANES must be in 1..4096"
#endif
#if !defined(__BYTE_ORDER__) || __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the PIL protocol is little-endian; this target is not"
#endif
#if defined(CDRLOA_PIL_TEST_FLIP_STEP) || defined(CDRLOA_PIL_TEST_FAULT_STEP) ||             \
    defined(CDRLOA_PIL_TEST_HANG_STEP)
#define TEST_HOOKS 1u
#else
#define TEST_HOOKS 0u
#endif

#define STRINGIFY_(x) #x
#define STRINGIFY(x) STRINGIFY_(x)

#define PIL_MAGIC 0xC7u
#define PIL_VERSION 1u
#define TIMER_HZ 25000000u               /* mps2-an386 SYSCLK (QEMU hw/arm/mps2.c) */
#define INSTRUCTIONS_PER_TICK 40u        /* 1e9 ns / TIMER_HZ, at 1 ns per instruction */

enum {
    HEADER = 8,
    STEP_RECORD = 8 + 8 * CDRLOA_POLICY_SENSORS,
    STEP_REPLY = 24,
    INFO = 128,
    MAX_PAYLOAD = CDRLOA_PIL_LANES * STEP_RECORD,
    MAX_REPLY = CDRLOA_PIL_LANES * STEP_REPLY > INFO ? CDRLOA_PIL_LANES * STEP_REPLY : INFO,
};

enum {
    ERR_MAGIC = 1,
    ERR_TYPE = 2,
    ERR_COUNT = 3,
    ERR_LENGTH = 4,
    ERR_LANE = 5,
    ERR_FIELD = 6,
};

/* ---- semihosting ---------------------------------------------------------------------------- */

#define SYS_OPEN 0x01u
#define SYS_WRITE 0x05u
#define SYS_READ 0x06u

static uint32_t semihost(uint32_t op, const void *arg) {
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

static int32_t open_host(const char *path, uint32_t mode) {
    const uint32_t block[3] = {(uint32_t)(uintptr_t)path, mode, (uint32_t)strlen(path)};
    return (int32_t)semihost(SYS_OPEN, block);
}

static int32_t channel_in = -1, channel_out = -1;

/* Reads exactly n bytes; returns how many it got before the end of input (n when complete). */
static uint32_t read_fully(uint8_t *buffer, uint32_t n) {
    uint32_t got = 0;
    while (got < n) {
        const uint32_t block[3] = {(uint32_t)channel_in, (uint32_t)(uintptr_t)(buffer + got),
                                   n - got};
        const uint32_t left = semihost(SYS_READ, block); /* bytes NOT read */
        if (left >= n - got) break;                       /* end of input (or an error) */
        got += (n - got) - left;
    }
    return got;
}

static void write_fully(const uint8_t *buffer, uint32_t n) {
    while (n > 0) {
        const uint32_t block[3] = {(uint32_t)channel_out, (uint32_t)(uintptr_t)buffer, n};
        const uint32_t left = semihost(SYS_WRITE, block); /* bytes NOT written */
        if (left >= n) {                                  /* the host is gone */
            cdrloa_m4_console("cdrloa pil: cannot write the reply (host gone) - exit code 0\n");
            cdrloa_m4_exit(CDRLOA_M4_EXIT_OK);
        }
        buffer += n - left;
        n = left;
    }
}

/* ---- little-endian fields ------------------------------------------------------------------- */

static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | p[1] << 8); }
static uint32_t get32(const uint8_t *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static void put16(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static void put32(uint8_t *p, uint32_t v) {
    put16(p, v);
    put16(p + 2, v >> 16);
}

/* ---- the instruction counter (SysTick on the virtual clock) -------------------------------- */

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define SYST_MASK 0x00FFFFFFu

static void timer_start(void) {
    SYST_RVR = SYST_MASK; /* free-running 24-bit down-counter: wraps after 2^24 ticks, 0.67 s */
    SYST_CVR = 0u;
    SYST_CSR = 0x5u; /* ENABLE | CLKSOURCE (processor clock), no interrupt */
}

static uint32_t ticks_between(uint32_t before, uint32_t after) {
    return (before - after) & SYST_MASK;
}

/* ---- messages ------------------------------------------------------------------------------- */

static cdrloa_policy_state lanes[CDRLOA_PIL_LANES];
static uint8_t request[HEADER + MAX_PAYLOAD] __attribute__((aligned(8)));
static uint8_t reply[HEADER + MAX_REPLY] __attribute__((aligned(8)));
static uint32_t steps_done; /* step records run this session (the test hooks count them) */

static void send(uint8_t type, uint32_t count, uint32_t length) {
    reply[0] = PIL_MAGIC;
    reply[1] = type;
    put16(reply + 2, count);
    put32(reply + 4, length);
    write_fully(reply, HEADER + length);
}

static char *append(char *out, const char *text) {
    while (*text) *out++ = *text++;
    return out;
}

static char *decimal(char *out, uint32_t value) {
    char digits[10];
    int n = 0;
    do {
        digits[n++] = (char)('0' + value % 10u);
        value /= 10u;
    } while (value);
    while (n) *out++ = digits[--n];
    return out;
}

/* 'e' reply: "<text1><number><text2>" */
static void send_error(uint32_t code, const char *text1, uint32_t number, const char *text2) {
    char *const start = (char *)reply + HEADER;
    char *p = append(start, text1);
    if (number != UINT32_MAX) p = decimal(p, number);
    p = append(p, text2);
    send('e', code, (uint32_t)(p - start));
}

static void hello(void) {
    uint8_t *p = reply + HEADER;
    memset(p, 0, INFO);
    put16(p + 0, PIL_VERSION);
    put16(p + 2, CDRLOA_POLICY_SENSORS);
    put16(p + 4, CDRLOA_POLICY_ACTIONS);
    put16(p + 6, CDRLOA_PIL_LANES);
    put16(p + 8, CDRLOA_POLICY_FRAMES);
    put16(p + 10, CDRLOA_POLICY_FEATURES);
    put32(p + 12, (uint32_t)cdrloa_policy_state_size());
    put32(p + 16, TIMER_HZ);
    put32(p + 20, (uint32_t)cdrloa_m4_stack_size());
    put32(p + 24, TEST_HOOKS);
    memcpy(p + 32, CDRLOA_POLICY_ONNX_SHA256, 64);
    const char network[] = STRINGIFY(CDRLOA_POLICY_NETWORK);
    memcpy(p + 96, network, sizeof network - 1 < 32 ? sizeof network - 1 : 32);
    send('h', 0, INFO);
}

static void reset(uint32_t count) {
    for (uint32_t i = 0; i < count; i++) {
        const uint32_t lane = get16(request + HEADER + 2 * i);
        if (lane >= CDRLOA_PIL_LANES) {
            char *const start = (char *)reply + HEADER;
            char *p = decimal(append(start, "reset record "), i);
            p = decimal(append(p, ": lane "), lane);
            p = decimal(append(p, " is out of range (the image has "), CDRLOA_PIL_LANES);
            p = append(p, " lanes)");
            send('e', ERR_LANE, (uint32_t)(p - start));
            return;
        }
    }
    for (uint32_t i = 0; i < count; i++) {
        cdrloa_policy_reset(&lanes[get16(request + HEADER + 2 * i)]);
    }
    send('r', count, 0);
}

static void step(uint32_t count) {
    for (uint32_t i = 0; i < count; i++) { /* all records valid, or none applied */
        const uint8_t *record = request + HEADER + i * STEP_RECORD;
        const uint32_t lane = get16(record), flags = get16(record + 2);
        const char *field = NULL;
        uint32_t value = 0;
        if (lane >= CDRLOA_PIL_LANES) {
            field = "lane", value = lane;
        } else if (flags & ~1u) {
            field = "flags", value = flags;
        } else if (get32(record + 4) != 0u) {
            field = "reserved word", value = get32(record + 4);
        }
        if (field) {
            char *const start = (char *)reply + HEADER;
            char *p = decimal(append(start, "step record "), i);
            p = append(append(append(p, ": "), field), " ");
            p = decimal(p, value);
            p = append(p, lane >= CDRLOA_PIL_LANES ? " is out of range (the image has " : "");
            if (lane >= CDRLOA_PIL_LANES) p = append(decimal(p, CDRLOA_PIL_LANES), " lanes)");
            else p = append(p, flags & ~1u ? " has unknown bits (only bit 0, reset, is defined)"
                                           : " must be 0");
            send('e', lane >= CDRLOA_PIL_LANES ? ERR_LANE : ERR_FIELD, (uint32_t)(p - start));
            return;
        }
    }
    for (uint32_t i = 0; i < count; i++) {
        const uint8_t *record = request + HEADER + i * STEP_RECORD;
        cdrloa_policy_state *state = &lanes[get16(record)];
        double sensors[CDRLOA_POLICY_SENSORS];
        memcpy(sensors, record + 8, sizeof sensors); /* little-endian binary64, as the host's */
        if (get16(record + 2) & 1u) cdrloa_policy_reset(state);
        steps_done++;
#ifdef CDRLOA_PIL_TEST_FAULT_STEP
        if (steps_done == (uint32_t)(CDRLOA_PIL_TEST_FAULT_STEP)) __asm__ volatile("udf #0");
#endif
#ifdef CDRLOA_PIL_TEST_HANG_STEP
        while (steps_done == (uint32_t)(CDRLOA_PIL_TEST_HANG_STEP)) __asm__ volatile("" ::: "memory");
#endif
        double tau_u, tau_r;
        const uint32_t before = SYST_CVR;
        int action = cdrloa_policy_step(state, sensors, &tau_u, &tau_r);
        const uint32_t after = SYST_CVR;
        if (action == CDRLOA_POLICY_BAD_INPUT) { /* nothing changed: the commands in force */
            tau_u = state->tau_u;
            tau_r = state->tau_r;
        }
#ifdef CDRLOA_PIL_TEST_FLIP_STEP
        if (steps_done == (uint32_t)(CDRLOA_PIL_TEST_FLIP_STEP) && action >= 0) {
            action = (action + 1) % CDRLOA_POLICY_ACTIONS;
        }
#endif
        uint8_t *out = reply + HEADER + i * STEP_REPLY;
        put32(out, (uint32_t)action);
        put32(out + 4, ticks_between(before, after) * INSTRUCTIONS_PER_TICK);
        memcpy(out + 8, &tau_u, 8);
        memcpy(out + 16, &tau_r, 8);
    }
    /* an overflow may have corrupted what the replies were computed from: no reply then */
    if (cdrloa_m4_stack_overflowed()) cdrloa_m4_exit(CDRLOA_M4_EXIT_STACK);
    send('s', count, count * STEP_REPLY);
}

static void calibrate(void) {
    uint32_t iterations = get32(request + HEADER);
    if (iterations == 0u) {
        send_error(ERR_FIELD, "calibrate: iterations must be >= 1, got 0", UINT32_MAX, "");
        return;
    }
    const uint32_t n = iterations;
    const uint32_t before = SYST_CVR;
    __asm__ volatile("1: subs %0, %0, #1\n\t"
                     "bne 1b\n\t"
                     : "+r"(iterations)
                     :
                     : "cc"); /* exactly 2 instructions per iteration */
    const uint32_t after = SYST_CVR;
    put32(reply + HEADER, n);
    put32(reply + HEADER + 4, ticks_between(before, after) * INSTRUCTIONS_PER_TICK);
    send('c', 0, 8);
}

/* Reads and drops `length` payload bytes, keeping the framing. */
static void discard(uint32_t length) {
    while (length > 0) {
        const uint32_t chunk = length < sizeof request ? length : (uint32_t)sizeof request;
        if (read_fully(request, chunk) != chunk) {
            cdrloa_m4_console("cdrloa pil: end of input inside a message - exit code 2\n");
            cdrloa_m4_exit(CDRLOA_M4_EXIT_BAD_INPUT);
        }
        length -= chunk;
    }
}

/* Expected payload length for a type and count; 0 = the type is unknown (*known = 0). */
static uint32_t expected_length(uint8_t type, uint32_t count, int *known, uint32_t *max_count) {
    *known = 1;
    *max_count = 0;
    switch (type) {
    case 'H':
    case 'Q': return 0;
    case 'C': return 4;
    case 'R': *max_count = CDRLOA_PIL_LANES; return 2 * count;
    case 'S': *max_count = CDRLOA_PIL_LANES; return count * STEP_RECORD;
    default: *known = 0; return 0;
    }
}

static void serve_one(void) {
    const uint32_t got = read_fully(request, HEADER);
    if (got == 0) cdrloa_m4_exit(CDRLOA_M4_EXIT_OK); /* the host closed the channel */
    if (got < HEADER) {
        cdrloa_m4_console("cdrloa pil: end of input inside a message header - exit code 2\n");
        cdrloa_m4_exit(CDRLOA_M4_EXIT_BAD_INPUT);
    }
    const uint8_t type = request[1];
    const uint32_t count = get16(request + 2), length = get32(request + 4);
    if (request[0] != PIL_MAGIC) {
        send_error(ERR_MAGIC, "bad magic byte ", request[0],
                   " (expected 199 = 0xC7): framing lost, the target stops (exit code 2)");
        cdrloa_m4_console("cdrloa pil: bad magic byte: framing lost - exit code 2\n");
        cdrloa_m4_exit(CDRLOA_M4_EXIT_BAD_INPUT);
    }
    int known;
    uint32_t max_count;
    const uint32_t expected = expected_length(type, count, &known, &max_count);
    if (!known) {
        discard(length);
        send_error(ERR_TYPE, "unknown message type ", type, " (known: H R S C Q)");
        return;
    }
    if (max_count ? (count < 1 || count > max_count) : count != 0) {
        discard(length);
        char *const start = (char *)reply + HEADER;
        char *p = append(start, "message '");
        *p++ = (char)type;
        p = decimal(append(p, "': count "), count);
        if (max_count) p = append(decimal(append(p, " must be in 1.."), max_count), " (lanes)");
        else p = append(p, " must be 0");
        send('e', ERR_COUNT, (uint32_t)(p - start));
        return;
    }
    if (length != expected) {
        discard(length);
        char *const start = (char *)reply + HEADER;
        char *p = append(start, "message '");
        *p++ = (char)type;
        p = decimal(append(p, "': payload length "), length);
        p = append(decimal(append(p, ", expected "), expected), " for its count");
        send('e', ERR_LENGTH, (uint32_t)(p - start));
        return;
    }
    if (read_fully(request + HEADER, length) != length) {
        cdrloa_m4_console("cdrloa pil: end of input inside a message - exit code 2\n");
        cdrloa_m4_exit(CDRLOA_M4_EXIT_BAD_INPUT);
    }
    switch (type) {
    case 'H': hello(); break;
    case 'R': reset(count); break;
    case 'S': step(count); break;
    case 'C': calibrate(); break;
    case 'Q': send('q', 0, 0); cdrloa_m4_exit(CDRLOA_M4_EXIT_OK);
    default: break;
    }
}

int main(void) {
    channel_in = open_host("/dev/stdin", 0u);  /* mode 0: "r" */
    channel_out = open_host("/dev/stdout", 4u); /* mode 4: "w" */
    if (channel_in < 0 || channel_out < 0) {
        cdrloa_m4_console("cdrloa pil: cannot open /dev/stdin and /dev/stdout over semihosting "
                          "(run QEMU with -semihosting-config enable=on,target=native) - exit "
                          "code 2\n");
        cdrloa_m4_exit(CDRLOA_M4_EXIT_BAD_INPUT);
    }
    for (int i = 0; i < CDRLOA_PIL_LANES; i++) cdrloa_policy_reset(&lanes[i]);
    timer_start();
    for (;;) {
        serve_one();
        if (cdrloa_m4_stack_overflowed()) cdrloa_m4_exit(CDRLOA_M4_EXIT_STACK);
    }
}
