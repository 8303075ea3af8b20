/*
 * Who hears whom in one active set: topology.heard_by of thmas_hil/algorithm/topology.py, the
 * one C function of it. The board core (thmas_board.c) and the simulator's compiled kernel
 * (thmas_hil/simulation/kernel.c) both call it, so a topology is written once in C too: a new
 * one is a value in the DBC's GAIN.TOPOLOGY table (its code, generated into thmas.h), a class
 * in topology.py and a case here.
 */
#ifndef THMAS_TOPOLOGY_H
#define THMAS_TOPOLOGY_H

#include <stdint.h>

#include "thmas.h"

/* the most agents one follower hears */
#define THMAS_MAX_HEARD 3u
/* the leader's place in what thmas_heard returns */
#define THMAS_HEARD_LEADER UINT32_MAX

/* The agents the follower at position pos (0-based) of a sorted active set of n hears, in
   summation order (eq. 23): positions in the set, or THMAS_HEARD_LEADER. Returns how many
   (0 for a topology code it does not know). */
static inline uint32_t thmas_heard(uint32_t topology, uint32_t n, uint32_t pos, uint32_t *out)
{
    switch (topology) {
    case THMAS_GAIN_TOPOLOGY_RING_CHOICE: /* L -> s_0 -> s_1 -> ... -> s_last -> s_0 */
        if (pos == 0u) {
            out[0] = THMAS_HEARD_LEADER;
            out[1] = n - 1u;
            return n >= 2u ? 2u : 1u;
        }
        out[0] = pos - 1u;
        return 1u;
    case THMAS_GAIN_TOPOLOGY_BIDIRECTIONAL_RING_CHOICE: /* both ring neighbours; L feeds s_0 */
        if (n == 1u) {
            out[0] = THMAS_HEARD_LEADER;
            return 1u;
        }
        if (pos == 0u) {
            out[0] = THMAS_HEARD_LEADER;
            out[1] = 1u;
            out[2] = n - 1u;
            return n == 2u ? 2u : 3u;
        }
        out[0] = pos - 1u;
        out[1] = (pos + 1u) % n;
        return n == 2u ? 1u : 2u;
    case THMAS_GAIN_TOPOLOGY_STAR_CHOICE: /* the leader feeds every active follower */
        out[0] = THMAS_HEARD_LEADER;
        return 1u;
    default:
        return 0u;
    }
}

#endif
