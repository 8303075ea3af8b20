/* A Cortex-M4F start for qemu-system-arm's mps2-an386 (tests/test_firmware_target.py): the
   vector table at address 0 (initial stack pointer at the top of its 4 MB SRAM, the reset
   handler), the FPU enabled (CPACR: CP10 and CP11 full access), then newlib's _start, which
   takes argv through semihosting and calls main. */
#include <stdint.h>

extern void _start(void);

static void reset(void)
{
    *(volatile uint32_t *)0xE000ED88u |= 0xFu << 20;
    __asm volatile("dsb\n isb");
    _start();
    for (;;) {
    }
}

static void halt(void)
{
    for (;;) {
    }
}

__attribute__((section(".vectors"), used)) static const uintptr_t vectors[16] = {
    0x20400000u, (uintptr_t)reset, (uintptr_t)halt, (uintptr_t)halt, (uintptr_t)halt,
    (uintptr_t)halt, (uintptr_t)halt, 0, 0, 0, 0, (uintptr_t)halt, (uintptr_t)halt, 0,
    (uintptr_t)halt, (uintptr_t)halt,
};
