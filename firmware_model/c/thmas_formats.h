/* The frames' formats, the DBC's ThmasFrameFormat: generated from thmas.dbc by
   tools/gen_c (thmas_hil/protocol/codegen.py), do not edit. */
#ifndef THMAS_FORMATS_H
#define THMAS_FORMATS_H

#include <stdbool.h>
#include <stdint.h>

#include "thmas.h"

/* Whether the frame of DBC frame ID `base` is a CAN FD frame on a CAN FD network
   (else it is classic on every network: CiA 301's). */
static inline bool thmas_network_format(uint32_t base)
{
    switch (base) {
    case THMAS_STATE_FRAME_ID:
    case THMAS_SYNC_FRAME_ID:
    case THMAS_REF_FRAME_ID:
    case THMAS_GAIN_FRAME_ID:
    case THMAS_SAFE_FRAME_ID:
        return true;
    default: return false;
    }
}

/* Whether the frame of DBC frame ID `base` carries the E2E CRC in its last byte
   (its DBC message has a CRC signal). */
static inline bool thmas_protected(uint32_t base)
{
    switch (base) {
    case THMAS_EMCY_FRAME_ID:
    case THMAS_STATE_FRAME_ID:
    case THMAS_SYNC_FRAME_ID:
    case THMAS_REF_FRAME_ID:
    case THMAS_GAIN_FRAME_ID:
    case THMAS_SAFE_FRAME_ID:
        return true;
    default: return false;
    }
}

#endif
