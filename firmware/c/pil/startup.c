/* startup.c -- vector table and fault handler for the mps2-an386 board
 * (Cortex-M4) under QEMU: the board locks up at reset without a vector
 * table at address 0.  Reset jumps to newlib's rdimon crt0 (_start: bss,
 * stack from semihosting, main, exit).  A fault ends the run over
 * semihosting (SYS_EXIT, RunTimeErrorUnknown) instead of hanging. */
#include <stdint.h>

extern void _start(void);
extern uint32_t __stack_top;

void fw_reset_handler(void);
void fw_fault_handler(void);

void fw_reset_handler(void)
{
    _start();
    for (;;) {
    }
}

void fw_fault_handler(void)
{
    register uint32_t r0 __asm__("r0") = 0x18u;       /* SYS_EXIT */
    register uint32_t r1 __asm__("r1") = 0x20023u;    /* ADP_Stopped_RunTimeErrorUnknown */
    __asm__ volatile("bkpt 0xab" : : "r"(r0), "r"(r1) : "memory");
    for (;;) {
    }
}

__attribute__((section(".vectors"), used)) const void *const fw_vectors[16] = {
    &__stack_top,             /* initial SP */
    (const void *)fw_reset_handler,
    (const void *)fw_fault_handler, /* NMI */
    (const void *)fw_fault_handler, /* HardFault */
    (const void *)fw_fault_handler, /* MemManage */
    (const void *)fw_fault_handler, /* BusFault */
    (const void *)fw_fault_handler, /* UsageFault */
    0, 0, 0, 0,
    (const void *)fw_fault_handler, /* SVC */
    (const void *)fw_fault_handler, /* DebugMon */
    0,
    (const void *)fw_fault_handler, /* PendSV */
    (const void *)fw_fault_handler, /* SysTick (never enabled as an interrupt) */
};
