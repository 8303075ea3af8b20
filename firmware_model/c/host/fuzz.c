/*
 * fuzz: libFuzzer's target for the board core's receive path (thmas_board_rx and what it
 * drives: NMT, SDO, SYNC segments, the step's in-neighbour states, the plant's input), built
 * with -fsanitize=fuzzer,address,undefined (`make fuzz`, clang): tests/test_firmware_fuzz.py
 * runs it briefly over the seed corpus kept in firmware_model/c/fuzz/corpus (frames of real
 * runs), tools/c_check --fuzz S for S seconds.
 *
 * An input is a header and records:
 *   header  n-1 (mod 127), module-1 (mod n), id_offset (mod 128 - n), flags (1 autostart,
 *           2 CAN FD, 4 MMC plant)
 *   record  op: 0 boot, 1 tick, else a frame; dt (ms, one byte: the time moves on by it);
 *           a frame: id (2 bytes, little-endian; bit 15 extended), flags (1 remote, 2 error,
 *           4 FD), len, then len bytes (up to 64)
 * Besides the sanitizers' findings it aborts on what the core must never do: send a frame of
 * more than 8 bytes or off the board's own IDs, or leave NMT's states.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "thmas.h"
#include "thmas_board.h"

static double x;
static uint16_t node;
static bool mmc;

static void hw_send(void *ctx, uint32_t id, const uint8_t *data, uint8_t len, bool fd)
{
    (void)ctx;
    (void)data;
    (void)fd;
    uint32_t own = id - node;
    if (len > 8u || (own != THMAS_HEARTBEAT_FRAME_ID && own != THMAS_EMCY_FRAME_ID &&
                     own != THMAS_STATE_FRAME_ID && own != THMAS_SDO_RESPONSE_FRAME_ID)) {
        abort();
    }
}

static double hw_read(void *ctx)
{
    (void)ctx;
    return x;
}

static void hw_apply(void *ctx, double applied, uint32_t step)
{
    (void)ctx;
    double g = mmc ? fabs(0.5 + 2.0 * sin(314.159 * (double)step * 1e-4)) : 0.5;
    x = g * applied + x;
}

static void hw_safe(void *ctx)
{
    (void)ctx;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static thmas_board_t board;
    if (size < 4u) {
        return 0;
    }
    uint16_t n = (uint16_t)(1u + data[0] % 127u);
    uint16_t module = (uint16_t)(1u + data[1] % n);
    uint16_t offset = (uint16_t)(data[2] % (128u - n));
    bool autostart = (data[3] & 1u) != 0u, fd = (data[3] & 2u) != 0u;
    mmc = (data[3] & 4u) != 0u;
    node = (uint16_t)(offset + module);
    x = 100.0;
    thmas_hw_t hw = {0, hw_send, hw_read, hw_apply, hw_safe};
    if (!thmas_board_init(&board, module, n, offset, 0.5, 1.0, autostart, fd, hw)) {
        abort(); /* every header above is a valid configuration */
    }
    double now = 0.0;
    size_t i = 4u;
    while (i + 2u <= size) {
        uint8_t op = data[i];
        now += data[i + 1u] * 1e-3;
        i += 2u;
        if (op == 0u) {
            thmas_board_boot(&board, now);
        } else if (op == 1u) {
            thmas_board_tick(&board, now);
        } else {
            if (i + 4u > size) {
                break;
            }
            thmas_frame_t f;
            memset(&f, 0, sizeof f);
            uint16_t raw = (uint16_t)(data[i] | data[i + 1u] << 8);
            f.extended = (raw & 0x8000u) != 0u;
            f.id = f.extended ? (uint32_t)raw * 977u % 0x20000000u : raw & 0x7FFu;
            f.remote = (data[i + 2u] & 1u) != 0u;
            f.error = (data[i + 2u] & 2u) != 0u;
            f.fd = (data[i + 2u] & 4u) != 0u;
            uint8_t len = (uint8_t)(data[i + 3u] % 65u);
            i += 4u;
            if (i + len > size) {
                break;
            }
            f.len = len > 8u ? 9u : len;
            memcpy(f.data, data + i, len > 8u ? 8u : len);
            i += len;
            thmas_rx_t why = thmas_board_rx(&board, &f, now);
            if ((unsigned)why >= THMAS_RX_REASONS) {
                abort();
            }
        }
        uint8_t state = thmas_board_nmt(&board);
        if (state != THMAS_BOOT_UP && state != THMAS_STOPPED && state != THMAS_OPERATIONAL &&
            state != THMAS_PRE_OPERATIONAL && state != THMAS_SAFE) {
            abort();
        }
    }
    return 0;
}
