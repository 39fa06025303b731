/* Start-up code for the Cortex-M4F kit images on QEMU's mps2-an386 (memory map: mps2_an386.ld).
 *
 * Reset_Handler enables the FPU (CPACR CP10/CP11 full access) before any C code runs - the image
 * is built with -mfloat-abi=hard, so any function may touch the FPU registers - then
 * cdrloa_m4_start copies .data from its load image, zeroes .bss, paints the stack, sets up
 * newlib (rdimon semihosting handles, constructors), calls main and passes its return value to
 * exit(), which newlib turns into a semihosting SYS_EXIT_EXTENDED: QEMU's exit code. Before
 * exiting it prints the stack high-water mark it measured, and exits CDRLOA_M4_EXIT_STACK (4)
 * instead when the whole stack reservation was used (an overflow into the heap). A fault
 * prints its name, the fault status registers and the faulting PC on the semihosting console
 * and exits CDRLOA_M4_EXIT_FAULT (3), so a crash fails the run instead of hanging it. The exit
 * codes are in cdrloa_m4.h and export/README.md. Linked with -nostartfiles: this replaces
 * newlib's crt0. */
#include <errno.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include "cdrloa_m4.h"

/* linker-script symbols (mps2_an386.ld) */
extern uint32_t __data_start__[], __data_end__[], __data_load__[];
extern uint32_t __bss_start__[], __bss_end__[];
extern uint32_t __StackLimit[], __StackTop[];
extern char __end__[], __HeapLimit[];

int main(void);
void __libc_init_array(void);         /* newlib: runs .preinit_array / .init_array */
void initialise_monitor_handles(void); /* librdimon: opens the semihosting console */

void Reset_Handler(void);
void cdrloa_m4_start(void);
void *_sbrk(ptrdiff_t increment);
void _init(void);
void _fini(void);

static char *brk = __end__; /* the end of the heap in use, moved by _sbrk */

#define STACK_PAINT 0xA5A5A5A5u
#define SYS_WRITE0 0x04u
#define SYS_EXIT_EXTENDED 0x20u
#define ADP_STOPPED_APPLICATION_EXIT 0x20026u

static uint32_t semihost(uint32_t op, const void *arg) {
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

void cdrloa_m4_console(const char *text) { semihost(SYS_WRITE0, text); }

__attribute__((noreturn)) static void semihost_exit(uint32_t code) {
    const uint32_t block[2] = {ADP_STOPPED_APPLICATION_EXIT, code};
    semihost(SYS_EXIT_EXTENDED, block);
    for (;;) {
    }
}

static char *hex32(char *out, uint32_t value) {
    *out++ = '0';
    *out++ = 'x';
    for (int shift = 28; shift >= 0; shift -= 4) {
        *out++ = "0123456789abcdef"[(value >> shift) & 15u];
    }
    return out;
}

static char *append(char *out, const char *text) {
    while (*text) *out++ = *text++;
    return out;
}

#define SCB_CFSR (*(volatile const uint32_t *)0xE000ED28u)
#define SCB_HFSR (*(volatile const uint32_t *)0xE000ED2Cu)

/* CFSR bits (MemManage, BusFault, UsageFault status), named in the fault message */
static const struct {
    uint8_t bit;
    const char *name;
} cfsr_bits[] = {
    {0, "IACCVIOL"}, {1, "DACCVIOL"}, {3, "MUNSTKERR"}, {4, "MSTKERR"}, {5, "MLSPERR"},
    {8, "IBUSERR"}, {9, "PRECISERR"}, {10, "IMPRECISERR"}, {11, "UNSTKERR"}, {12, "STKERR"},
    {13, "LSPERR"}, {16, "UNDEFINSTR"}, {17, "INVSTATE"}, {18, "INVPC"}, {19, "NOCP"},
    {24, "UNALIGNED"}, {25, "DIVBYZERO"},
};

static const char *const fault_names[] = {"NMI", "HardFault", "MemManage fault", "BusFault",
                                          "UsageFault", "unexpected exception or interrupt"};

/* "cdrloa m4: HardFault (CFSR 0x... UNDEFINSTR, HFSR 0x..., PC 0x...) - stopping, exit code 3"
 * on the console, then exit 3. `frame`: the exception frame the core stacked (PC at [6]). */
__attribute__((used, noreturn)) void cdrloa_m4_fault(const uint32_t *frame, uint32_t kind) {
    static char message[256];
    const uint32_t cfsr = SCB_CFSR;
    char *p = append(message, "cdrloa m4: ");
    p = append(p, fault_names[kind < 6 ? kind : 5]);
    p = hex32(append(p, " (CFSR "), cfsr);
    for (size_t i = 0; i < sizeof cfsr_bits / sizeof cfsr_bits[0]; i++) {
        if (cfsr & (1u << cfsr_bits[i].bit)) p = append(append(p, " "), cfsr_bits[i].name);
    }
    p = hex32(append(p, ", HFSR "), SCB_HFSR);
    p = hex32(append(p, ", PC "), frame[6]);
    p = append(p, ") - stopping, exit code 3\n");
    *p = '\0';
    semihost(SYS_WRITE0, message);
    semihost_exit(CDRLOA_M4_EXIT_FAULT);
}

/* Naked, so that the stack is as the core left it: r0 = the stacked frame (MSP or PSP, by
 * EXC_RETURN bit 2), r1 = which exception. */
#define FAULT_ENTRY(function, kind)                                                            \
    __attribute__((naked)) static void function(void) {                                        \
        __asm__ volatile("tst lr, #4\n\t"                                                      \
                         "ite eq\n\t"                                                          \
                         "mrseq r0, msp\n\t"                                                   \
                         "mrsne r0, psp\n\t"                                                   \
                         "movs r1, #" #kind "\n\t"                                             \
                         "b cdrloa_m4_fault\n\t");                                             \
    }
FAULT_ENTRY(nmi_handler, 0)
FAULT_ENTRY(hardfault_handler, 1)
FAULT_ENTRY(memmanage_handler, 2)
FAULT_ENTRY(busfault_handler, 3)
FAULT_ENTRY(usagefault_handler, 4)
FAULT_ENTRY(unexpected_handler, 5)
#undef FAULT_ENTRY

typedef union {
    void (*handler)(void);
    void *stack_top;
} vector_entry;

/* Cortex-M vector table: initial SP, reset, the system exceptions, the AN386's 32 interrupts. */
__attribute__((section(".isr_vector"), used)) static const vector_entry vectors[16 + 32] = {
    {.stack_top = __StackTop},
    {.handler = Reset_Handler},
    {.handler = nmi_handler},
    {.handler = hardfault_handler},
    {.handler = memmanage_handler},
    {.handler = busfault_handler},
    {.handler = usagefault_handler},
    {0}, {0}, {0}, {0}, /* reserved */
    {.handler = unexpected_handler}, /* SVCall */
    {.handler = unexpected_handler}, /* DebugMonitor */
    {0},                             /* reserved */
    {.handler = unexpected_handler}, /* PendSV */
    {.handler = unexpected_handler}, /* SysTick */
#define H4 {.handler = unexpected_handler}, {.handler = unexpected_handler}, \
           {.handler = unexpected_handler}, {.handler = unexpected_handler}
    H4, H4, H4, H4, H4, H4, H4, H4, /* IRQ 0..31: none is enabled */
#undef H4
};

/* Naked and in assembly so that nothing can use the FPU before it is switched on. */
__attribute__((naked, noreturn)) void Reset_Handler(void) {
    __asm__ volatile(
        "movw r0, #0xED88\n\t" /* CPACR = 0xE000ED88 */
        "movt r0, #0xE000\n\t"
        "ldr r1, [r0]\n\t"
        "orr r1, r1, #(0xF << 20)\n\t" /* CP10 and CP11: full access */
        "str r1, [r0]\n\t"
        "dsb\n\t"
        "isb\n\t"
        "b cdrloa_m4_start\n\t");
}

static uint32_t *current_sp(void) {
    uint32_t *sp;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    return sp;
}

size_t cdrloa_m4_stack_high_water(void) {
    const volatile uint32_t *p = __StackLimit;
    while (p < __StackTop && *p == STACK_PAINT) p++;
    return (size_t)((uintptr_t)__StackTop - (uintptr_t)p);
}

size_t cdrloa_m4_stack_size(void) {
    return (size_t)((uintptr_t)__StackTop - (uintptr_t)__StackLimit);
}

int cdrloa_m4_stack_overflowed(void) {
    return *(volatile const uint32_t *)__StackLimit != STACK_PAINT;
}

void cdrloa_m4_exit(int code) {
    if (cdrloa_m4_stack_overflowed()) {
        semihost(SYS_WRITE0, "cdrloa m4: stack overflow: the stack reservation was used up; "
                             "give it more (make STACK_SIZE=N, __stack_size__) - exit code 4\n");
        semihost_exit(CDRLOA_M4_EXIT_STACK);
    }
    semihost_exit((uint32_t)code);
}

void cdrloa_m4_start(void) {
    const size_t data_words = (size_t)(__data_end__ - __data_start__);
    const size_t bss_words = (size_t)(__bss_end__ - __bss_start__);
    /* volatile: a plain loop could become a memcpy/memset call, which paints its own frame */
    volatile uint32_t *dst = __data_start__;
    for (size_t i = 0; i < data_words; i++) dst[i] = __data_load__[i];
    dst = __bss_start__;
    for (size_t i = 0; i < bss_words; i++) dst[i] = 0u;
    /* paint the free stack, leaving 64 bytes below this frame untouched */
    volatile uint32_t *paint = __StackLimit;
    uint32_t *const stop = current_sp() - 16;
    while ((uintptr_t)paint < (uintptr_t)stop) *paint++ = STACK_PAINT;

    initialise_monitor_handles();
    __libc_init_array();
    const int rc = main();
    const size_t used = cdrloa_m4_stack_high_water();
    const size_t size = cdrloa_m4_stack_size();
    printf("m4: stack high-water mark %u of %u bytes, heap used %u of %u bytes\n",
           (unsigned)used, (unsigned)size, (unsigned)(brk - __end__),
           (unsigned)(__HeapLimit - __end__));
    if (used >= size) { /* the bottom word is written: the stack ran into the heap below it */
        printf("m4: stack overflow: give it more (make STACK_SIZE=N, __stack_size__)\n");
        exit(CDRLOA_M4_EXIT_STACK);
    }
    exit(rc);
}

/* newlib's malloc grows its arena with _sbrk; this one keeps it inside the linker script's
 * fixed heap (librdimon's only checks against the stack pointer). */
void *_sbrk(ptrdiff_t increment) {
    if (increment > __HeapLimit - brk || increment < __end__ - brk) {
        errno = ENOMEM;
        return (void *)-1;
    }
    char *const previous = brk;
    brk += increment;
    return previous;
}

/* __libc_init_array calls these; with -nostartfiles there is no crti.o to provide them. */
void _init(void) {}
void _fini(void) {}
