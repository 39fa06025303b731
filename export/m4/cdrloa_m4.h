/* What m4/startup.c offers the images built on it (harness/main.c, pil/pil.c): the exit codes
 * every kit image hands to QEMU (semihosting SYS_EXIT_EXTENDED), the stack checks and a raw
 * exit that bypasses newlib's stdio. */
#ifndef CDRLOA_M4_H
#define CDRLOA_M4_H

#include <stddef.h>

/* QEMU's exit status for every kit image (documented in export/README.md, "Exit codes"). */
#define CDRLOA_M4_EXIT_OK 0          /* ran to the end / the host closed the PIL session */
#define CDRLOA_M4_EXIT_MISMATCH 1    /* harness: an action differs from the recording */
#define CDRLOA_M4_EXIT_BAD_INPUT 2   /* PIL: framing lost or input truncated (see stderr) */
#define CDRLOA_M4_EXIT_FAULT 3       /* HardFault, MemManage, BusFault, UsageFault, NMI, ... */
#define CDRLOA_M4_EXIT_STACK 4       /* the stack reservation was used up (overflow) */

/* Bytes of the stack reservation ever written (found from the paint startup.c left). */
size_t cdrloa_m4_stack_high_water(void);
/* Bytes reserved for the stack (__StackTop - __StackLimit: STACK_SIZE, default 16 KiB). */
size_t cdrloa_m4_stack_size(void);
/* 1 when the bottom word of the stack reservation was written: the stack overflowed into the
 * heap below it (or is about to). */
int cdrloa_m4_stack_overflowed(void);
/* Ends the program: CDRLOA_M4_EXIT_STACK (after a message on the semihosting console) when the
 * stack overflowed, else `code`. No stdio: safe when stdout carries a binary protocol. */
__attribute__((noreturn)) void cdrloa_m4_exit(int code);
/* Writes a NUL-terminated message to the semihosting console (SYS_WRITE0: QEMU's stderr when
 * no semihosting chardev is given), unbuffered; usable from fault handlers. */
void cdrloa_m4_console(const char *text);

#endif
