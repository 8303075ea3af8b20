/* Per-frame handling time of the C core on this host: one board of N = 12 (ring, quantised),
   steps of SYNC + 11 neighbours' STATE frames, timed over many steps. */
#include <stdio.h>
#include <string.h>
#include <time.h>

#include "thmas.h"
#include "thmas_board.h"

static double x = 100.0;
static void hw_send(void *c, uint32_t id, const uint8_t *d, uint8_t n, bool fd)
{
    (void)c; (void)id; (void)d; (void)n; (void)fd;
}
static double hw_read(void *c)
{
    (void)c;
    return x;
}
static void hw_apply(void *c, double a, uint32_t k)
{
    (void)c; (void)k;
    x += 0.5 * a;
}
static void hw_safe(void *c)
{
    (void)c;
}

static thmas_frame_t frame(uint32_t id, const uint8_t *data, uint8_t len)
{
    thmas_frame_t f;
    memset(&f, 0, sizeof f);
    f.id = id;
    f.len = len;
    memcpy(f.data, data, len);
    f.data[len - 1u] = thmas_frame_crc(id, f.data, len, (uint8_t)(len - 1u));
    return f;
}

static double seconds(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

int main(void)
{
    enum { N = 12, STEPS = 200000 };
    static thmas_board_t b;
    thmas_hw_t hw = {0, hw_send, hw_read, hw_apply, hw_safe};
    uint8_t d[8];
    (void)thmas_board_init(&b, 2, N, 0, 60.0, 0.0, false, false, hw); /* no watchdog trip, heartbeat */
    thmas_board_boot(&b, 0.0);
    thmas_frame_t f = {0};
    f.id = THMAS_NMT_FRAME_ID; /* CiA 301 NMT START to every node: no E2E CRC */
    f.len = THMAS_NMT_LENGTH;
    f.data[0] = THMAS_CMD_START;
    (void)thmas_board_rx(&b, &f, 0.0);
    struct thmas_ref_t ref = {100.0f, 0, N, 1, 0};
    (void)thmas_ref_pack(d, &ref, 8);
    f = frame(THMAS_REF_FRAME_ID, d, 8);
    (void)thmas_board_rx(&b, &f, 0.0);
    struct thmas_gain_t gain = {0.01f, N, 0, 1, 1, 0};
    (void)thmas_gain_pack(d, &gain, 8);
    f = frame(THMAS_GAIN_FRAME_ID, d, 8);
    (void)thmas_board_rx(&b, &f, 0.0);
    double t_sync = 0.0, t_state = 0.0;
    unsigned long states = 0;
    for (uint32_t k = 0; k < STEPS; k++) {
        struct thmas_sync_t s = {0, (uint16_t)(k % 4096u), 0xFFFu, 0};
        (void)thmas_sync_pack(d, &s, 8);
        thmas_frame_t sync = frame(THMAS_SYNC_FRAME_ID, d, 8);
        thmas_frame_t st[N];
        for (uint16_t j = 0; j < N - 1; j++) {
            uint16_t module = (uint16_t)(j < 1 ? 1 : j + 2);
            struct thmas_state_t v = {100.0f + (float)(k % 7u), (uint16_t)(k % 4096u), 0, 1, 0, 0,
                                      (uint8_t)((k + 1u) % 16u), 0};
            (void)thmas_state_pack(d, &v, 8);
            st[j] = frame(THMAS_STATE_FRAME_ID + module, d, 8);
        }
        double t0 = seconds();
        (void)thmas_board_rx(&b, &sync, (double)k * 1e-3);
        double t1 = seconds();
        for (uint16_t j = 0; j < N - 1; j++) {
            (void)thmas_board_rx(&b, &st[j], (double)k * 1e-3);
        }
        double t2 = seconds();
        t_sync += t1 - t0;
        t_state += t2 - t1;
        states += N - 1;
    }
    printf("C core, N = %d: SYNC (and the board's STATE out) %.3f us, STATE in %.3f us a frame "
           "(%lu STATE frames; %u active steps)\n",
           N, t_sync / STEPS * 1e6, t_state / (double)states * 1e6, states, b.counters.active_steps);
    return 0;
}
