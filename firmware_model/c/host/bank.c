/* Host side of the in-process C boards (firmware_model/cboard.py): one received frame handed
   to every board of a rack but its sender, in one call, as the bus delivers it to the other
   nodes (a board on real hardware gets it from its CAN controller instead). */
#include "thmas_board.h"

void thmas_bank_rx(thmas_board_t *const *boards, const uint16_t *modules, uint16_t n,
                   uint16_t sender, const thmas_frame_t *f, double now)
{
    for (uint16_t i = 0; i < n; i++) {
        if (modules[i] != sender) {
            (void)thmas_board_rx(boards[i], f, now);
        }
    }
}
