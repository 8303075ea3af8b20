/*
 * script: one board of the C core driven by a frame script, the same source built for the host
 * and, with the flags of `make size`, for a Cortex-M4F that qemu-system-arm runs (mps2-an386,
 * semihosting for the file and stdout): the two outputs must be equal byte for byte
 * (tests/test_firmware_target.py), so the binary a board flashes (soft double, hard-float ABI,
 * newlib, -Os) behaves as the core the differential tests prove equal to the Python board.
 *
 *   script FILE
 *
 * FILE, one operation a line, every number in hex (doubles as their IEEE-754 bits, so both
 * builds read the very same values):
 *   I module n offset watchdog heartbeat autostart fd w i_ac omega ts phase scale
 *   B t                      power on (boot-up)
 *   T t                      timers (watchdog, heartbeat)
 *   R t id flags len data    a received frame (flags: 1 extended, 2 remote, 4 error, 8 FD)
 * Output: each frame the board sends, `S id fd len data`, then after each operation
 * `X x nmt fault step rx` (x as its IEEE-754 bits; rx the receive verdict, thmas_rx_t). On the
 * Cortex-M, a last line `C kind frames ticks` per kind of frame taken (STATE, SYNC): SysTick's
 * ticks in thmas_board_rx, which under `qemu-system-arm -icount shift=0` (1 ns an instruction,
 * the 25 MHz SysTick) are 40 instructions each.
 * The plant is eq. (2) as thmas_hil/algorithm/plant.py (thmas_plant.h).
 */
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "thmas_board.h"
#include "thmas_plant.h"

static thmas_plant_t plant;
static double x;

#if defined(__arm__)
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
static uint32_t ticks_now(void)
{
    return SYST_CVR; /* counts down, 24 bits */
}
static void ticks_start(void)
{
    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* on, the processor's clock */
}
#else
static uint32_t ticks_now(void)
{
    return 0u;
}
static void ticks_start(void)
{
}
#endif

/* frames taken and ticks spent in thmas_board_rx: STATE, SYNC */
static unsigned long taken[2];
static unsigned long long spent[2];

static double bits_to_double(unsigned long long bits)
{
    double v;
    uint64_t b = (uint64_t)bits;
    memcpy(&v, &b, sizeof v);
    return v;
}

static unsigned long long double_bits(double v)
{
    uint64_t b;
    memcpy(&b, &v, sizeof b);
    return (unsigned long long)b;
}

static void hw_send(void *ctx, uint32_t id, const uint8_t *data, uint8_t len, bool fd)
{
    (void)ctx;
    printf("S %lx %d %u ", (unsigned long)id, fd ? 1 : 0, (unsigned)len);
    for (uint8_t i = 0; i < len; i++) {
        printf("%02x", (unsigned)data[i]);
    }
    printf("\n");
}

static double hw_read(void *ctx)
{
    (void)ctx;
    return x;
}

static void hw_apply(void *ctx, double applied, uint32_t step)
{
    (void)ctx;
    x = thmas_plant_step(&plant, x, applied, step);
}

static void hw_safe(void *ctx)
{
    (void)ctx;
}

static double read_double(FILE *in, int *ok)
{
    unsigned long long bits = 0;
    *ok = *ok && fscanf(in, "%llx", &bits) == 1;
    return bits_to_double(bits);
}

static unsigned long read_hex(FILE *in, int *ok)
{
    unsigned long v = 0;
    *ok = *ok && fscanf(in, "%lx", &v) == 1;
    return v;
}

int main(int argc, char **argv)
{
    static thmas_board_t board;
    FILE *in = argc > 1 ? fopen(argv[1], "r") : NULL;
    if (in == NULL) {
        printf("script: cannot open the script (usage: script FILE)\n");
        return 2;
    }
    char op;
    int ok = 1;
    ticks_start();
    thmas_rx_t rx = THMAS_RX_OK;
    while (ok && fscanf(in, " %c", &op) == 1) {
        if (op == 'I') {
            unsigned long module = read_hex(in, &ok), n = read_hex(in, &ok);
            unsigned long offset = read_hex(in, &ok);
            double watchdog = read_double(in, &ok), heartbeat = read_double(in, &ok);
            unsigned long autostart = read_hex(in, &ok), fd = read_hex(in, &ok);
            plant.w = read_double(in, &ok);
            plant.i_ac = read_double(in, &ok);
            plant.omega = read_double(in, &ok);
            plant.ts = read_double(in, &ok);
            plant.phase = read_double(in, &ok);
            plant.scale = read_double(in, &ok);
            x = read_double(in, &ok);
            thmas_hw_t hw = {0, hw_send, hw_read, hw_apply, hw_safe};
            ok = ok && thmas_board_init(&board, (uint16_t)module, (uint16_t)n, (uint16_t)offset,
                                        watchdog, heartbeat, autostart != 0u, fd != 0u, hw);
            continue;
        }
        double t = read_double(in, &ok);
        if (op == 'B') {
            thmas_board_boot(&board, t);
        } else if (op == 'T') {
            thmas_board_tick(&board, t);
        } else if (op == 'R') {
            thmas_frame_t f;
            memset(&f, 0, sizeof f);
            f.id = (uint32_t)read_hex(in, &ok);
            unsigned long flags = read_hex(in, &ok), len = read_hex(in, &ok);
            f.extended = (flags & 1u) != 0u;
            f.remote = (flags & 2u) != 0u;
            f.error = (flags & 4u) != 0u;
            f.fd = (flags & 8u) != 0u;
            f.len = (uint8_t)(len > 8u ? 9u : len);
            for (unsigned long i = 0; ok && i < len; i++) {
                unsigned byte = 0;
                ok = fscanf(in, "%2x", &byte) == 1;
                if (i < 8u) {
                    f.data[i] = (uint8_t)byte;
                }
            }
            uint32_t before = ticks_now();
            rx = thmas_board_rx(&board, &f, t);
            uint32_t ticks = (before - ticks_now()) & 0xFFFFFFu;
            int kind = (f.id & 0x780u) == 0x180u ? 0 : (f.id & 0x780u) == 0x200u ? 1 : -1;
            if (rx == THMAS_RX_OK && kind >= 0 && !f.extended) {
                taken[kind]++;
                spent[kind] += ticks;
            }
        } else {
            ok = 0;
        }
        printf("X %llx %u %x %ld %d\n", double_bits(x), (unsigned)thmas_board_nmt(&board),
               (unsigned)thmas_board_fault(&board), (long)thmas_board_step(&board), (int)rx);
    }
    fclose(in);
    if (!ok) {
        printf("script: malformed script\n");
        return 2;
    }
#if defined(__arm__)
    printf("C STATE %lu %llu SYNC %lu %llu\n", taken[0], spent[0], taken[1], spent[1]);
#endif
    return 0;
}
