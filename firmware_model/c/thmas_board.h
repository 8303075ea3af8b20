/*
 * thmas_board: the firmware core of one TH-MAS module board (a follower agent), in C99.
 *
 * The whole board of firmware_model/board.py with the receive checks of its rack
 * (thmas_hil/protocol/rx.py): a CiA 301 slave (NMT on 0x000, boot-up and heartbeat on 0x700 +
 * node, EMCY on 0x080 + node, an expedited SDO server over the objects of
 * thmas_hil/protocol/objects.py), safe state (the gateway's SAFE, the SYNC watchdog), the SYNC
 * continuity check, and the step: broadcast x_i(k) on SYNC (TPDO1, 0x180 + node), gather the
 * in-neighbours' STATE of step k in ring order, the consensus input (eq. 23), the quantiser
 * (eq. 30), the input applied to the plant.
 *
 * Portable: no heap, nothing from libc beyond <stdint.h>, <stdbool.h>, <stddef.h> and the
 * generated packing code (thmas.c, from the DBC); fixed-size state for N <= 127 (one CANopen
 * network: node-IDs id_offset + 1 .. id_offset + N <= 127); time given
 * in by the caller (seconds, as a double); frames in and out as (id, bytes). The arithmetic
 * is the Python model's: IEEE double for the law, float32 on the frames, so the C board and
 * the Python board agree bit for bit (the differential tests prove it).
 *
 * The hardware seam (thmas_hw_t) is four calls a board integrator implements: send a frame,
 * read the state (capacitor voltage, flow), apply the input, enter safe state (bypass).
 */
#ifndef THMAS_BOARD_H
#define THMAS_BOARD_H

#include <stdbool.h>
#include <stdint.h>

#include "thmas.h"

#ifdef __cplusplus
extern "C" {
#endif

#define THMAS_MAX_MODULES 127u /* CANopen node-IDs 1..127 */
#define THMAS_MASK_BITS 40u
#define THMAS_SEGMENTS_MAX 4u /* SYNC.SEGMENT 0..3 */
#define THMAS_K_MODULO 4096u
#define THMAS_ALIVE_MODULO 16u

/* The DBC's value tables, by short names (the codes are thmas.h's, generated from the DBC):
   the board's states (EMCY.NMT_STATE: CANopen's and safe state), the CiA 301 NMT commands
   (NMT.COMMAND) and the faults as EMCY error codes (EMCY.ERROR_CODE). GAIN.TOPOLOGY's codes
   are used as generated (thmas_topology.h). */
enum { THMAS_BOOT_UP = THMAS_EMCY_NMT_STATE_BOOT_UP_CHOICE,
       THMAS_STOPPED = THMAS_EMCY_NMT_STATE_STOPPED_CHOICE,
       THMAS_OPERATIONAL = THMAS_EMCY_NMT_STATE_OPERATIONAL_CHOICE,
       THMAS_PRE_OPERATIONAL = THMAS_EMCY_NMT_STATE_PRE_OPERATIONAL_CHOICE,
       THMAS_SAFE = THMAS_EMCY_NMT_STATE_SAFE_CHOICE };
enum { THMAS_CMD_START = THMAS_NMT_COMMAND_START_CHOICE,
       THMAS_CMD_STOP = THMAS_NMT_COMMAND_STOP_CHOICE,
       THMAS_CMD_PREOP = THMAS_NMT_COMMAND_ENTER_PREOPERATIONAL_CHOICE,
       THMAS_CMD_RESET_NODE = THMAS_NMT_COMMAND_RESET_NODE_CHOICE,
       THMAS_CMD_RESET_COMM = THMAS_NMT_COMMAND_RESET_COMMUNICATION_CHOICE };
enum { THMAS_FAULT_NONE = THMAS_EMCY_ERROR_CODE_NONE_CHOICE,
       THMAS_FAULT_SYNC_WATCHDOG = THMAS_EMCY_ERROR_CODE_SYNC_WATCHDOG_CHOICE,
       THMAS_FAULT_STATE_RANGE = THMAS_EMCY_ERROR_CODE_STATE_RANGE_CHOICE };

/* Why a received frame was dropped (as thmas_hil.protocol.codec.RejectReason). */
typedef enum {
    THMAS_RX_OK = 0,
    THMAS_RX_WRONG_FORMAT, /* extended, remote or error frame; CAN FD where classic, or back */
    THMAS_RX_UNKNOWN_ID,
    THMAS_RX_WRONG_LENGTH,
    THMAS_RX_BAD_CRC,
    THMAS_RX_OUT_OF_RANGE, /* a value outside the DBC, or no defined choice */
    THMAS_RX_NON_FINITE,
    THMAS_RX_STALE_STEP,
    THMAS_RX_REPEATED_ALIVE,
    THMAS_RX_STALE_ALIVE,
    THMAS_RX_OWN_ID, /* on one of the board's own IDs (STATE, EMCY, heartbeat, SDO answer) */
    THMAS_RX_REASONS
} thmas_rx_t;

/* A received CAN frame (len over 8: a CAN FD frame longer than any of the protocol's, its
   first 8 bytes in data). */
typedef struct {
    uint32_t id;
    bool extended, remote, error, fd;
    uint8_t len;
    uint8_t data[8];
} thmas_frame_t;

/* The hardware seam. */
typedef struct {
    void *ctx;
    /* queue a standard-ID data frame for transmission: a CAN FD frame with bit rate switching
       when fd, else a classic one */
    void (*send)(void *ctx, uint32_t id, const uint8_t *data, uint8_t len, bool fd);
    /* the state the board measures: capacitor voltage, flow */
    double (*read_state)(void *ctx);
    /* apply the input of step `step` (the steps applied so far): u_i, or n_i in {-1, 0, 1}
       (insertion) when quantised; 0 = bypass */
    void (*apply_input)(void *ctx, double applied, uint32_t step);
    /* enter safe state (bypass, n = 0) */
    void (*enter_safe)(void *ctx);
} thmas_hw_t;

typedef struct {
    uint32_t steps, active_steps, neighbour_missing, ignored_states, watchdog_trips;
    uint32_t segments_out_of_order, sync_rejected, out_of_range;
    uint32_t accepted, alive_gaps;
    uint32_t rejected[THMAS_RX_REASONS];
} thmas_counters_t;

typedef struct {
    /* configuration; the watchdog (2003h) and heartbeat (1017h) times in ms, SDO-writable */
    uint16_t module, n_modules, id_offset;
    uint16_t watchdog_ms, heartbeat_ms, watchdog_ms0, heartbeat_ms0; /* now, at power-on */
    bool autostart;
    bool fd; /* a CAN FD network (can.fd): the protocol's own frames are CAN FD frames */
    thmas_hw_t hw;
    /* NMT and parameters */
    uint8_t nmt;
    uint16_t fault;
    bool have_k_fb, have_x_leader, quantised;
    float k_fb, x_leader;
    uint8_t topology;
    int8_t n_applied;
    /* the SYNC segments of the step being received */
    uint16_t seg_have, seg_k;
    uint64_t seg_mask[THMAS_SEGMENTS_MAX];
    /* the step waiting for in-neighbours: who is heard (0 = leader) and what came */
    bool pending;
    uint16_t pend_k;
    uint8_t n_heard;
    uint16_t heard[3];
    bool got[3];
    float value[3];
    /* time bases and counters of the protocol */
    uint32_t k_abs, steps_begun;
    uint16_t k_wire;
    int32_t expect_k, sync_candidate, last_sync_k;
    double last_sync, last_heartbeat;
    bool have_last_sync;
    uint8_t alive_state, alive_emcy;
    /* receive checks: alive counters of REF, GAIN and every module's STATE and EMCY (0xFF:
       none) */
    uint8_t alive_ref, alive_gain, cand_ref, cand_gain;
    uint8_t alive_st[THMAS_MAX_MODULES + 1], cand_st[THMAS_MAX_MODULES + 1];
    uint8_t alive_em[THMAS_MAX_MODULES + 1], cand_em[THMAS_MAX_MODULES + 1];
    thmas_counters_t counters;
} thmas_board_t;

/* Set up board `module` (1..n_modules) of a system (node-ID id_offset + module <= 127); the
   watchdog and heartbeat in s (to ms, as objects 2003h and 1017h hold them); fd: a CAN FD
   network; false for ids out of range. */
bool thmas_board_init(thmas_board_t *b, uint16_t module, uint16_t n_modules, uint16_t id_offset,
                      double watchdog, double heartbeat, bool autostart, bool fd, thmas_hw_t hw);
/* Power on: boot-up, then pre-operational (operational with autostart), each a heartbeat. */
void thmas_board_boot(thmas_board_t *b, double now);
/* Timers: the SYNC watchdog and the heartbeat; call every few ms. */
void thmas_board_tick(thmas_board_t *b, double now);
/* One received frame: checked, then handled; returns why it was dropped (THMAS_RX_OK: taken). */
thmas_rx_t thmas_board_rx(thmas_board_t *b, const thmas_frame_t *f, double now);
/* Whether `f` is a SYNC the board would take as far as the frame goes (format, ID, length, CRC,
   ranges: not whether it is of the step expected), and of which step (in *k). */
bool thmas_board_sync_step(const thmas_board_t *b, const thmas_frame_t *f, uint16_t *k);
/* What a host (tests, the ctypes binding) reads of a board without knowing its layout. */
uint32_t thmas_board_size(void);
uint8_t thmas_board_nmt(const thmas_board_t *b);
/* index of the step in progress: SYNCs begun since power-on, from 0 (-1 before the first) */
int32_t thmas_board_step(const thmas_board_t *b);
/* the fault it reports (EMCY.ERROR_CODE; 0: none) */
uint16_t thmas_board_fault(const thmas_board_t *b);
/* whether its SYNC watchdog has been fed (a SYNC of the next step, REF, a command), and when
   (in *at: the `now` of that frame) */
bool thmas_board_fed(const thmas_board_t *b, double *at);
const thmas_counters_t *thmas_board_counters(const thmas_board_t *b);
/* CRC-8 SAE J1850 of a frame's data ID and data bytes but `crc_byte` (the E2E check). */
uint8_t thmas_frame_crc(uint32_t id, const uint8_t *data, uint8_t len, uint8_t crc_byte);

#ifdef __cplusplus
}
#endif
#endif
