/* One board's memory on a Cortex-M: the core's state for N <= 512 as a static object, and
   a stub seam (the figures of `make size` are the core's, not a board support package's). */
#include "thmas_board.h"

static thmas_board_t board;

static void send(void *ctx, uint32_t id, const uint8_t *data, uint8_t len, bool fd)
{
    (void)ctx;
    (void)id;
    (void)data;
    (void)len;
    (void)fd;
}

static double read_state(void *ctx)
{
    (void)ctx;
    return 0.0;
}

static void apply_input(void *ctx, double applied, uint32_t step)
{
    (void)ctx;
    (void)applied;
    (void)step;
}

static void enter_safe(void *ctx)
{
    (void)ctx;
}

bool board_start(uint16_t module, uint16_t n_modules)
{
    thmas_hw_t hw = {0, send, read_state, apply_input, enter_safe};
    return thmas_board_init(&board, module, n_modules, 0, 0.5, 1.0, false, false, hw);
}

thmas_rx_t board_rx(const thmas_frame_t *f, double now)
{
    return thmas_board_rx(&board, f, now);
}

void board_tick(double now)
{
    thmas_board_tick(&board, now);
}
