/*
 * thmas_gateway: the gateway's frames in C where they are most of its step, on a SocketCAN raw
 * socket or a socket pair (both carry struct can_frame / struct canfd_frame).
 *
 * In: the listener of thmas_hil/apps/listen.py takes the common frame here, a module's STATE
 * of the step in progress that passes every check of RxGuard.accept (format, ID, length, E2E
 * CRC, DBC ranges, finite x, the step) and whose alive counter is on from its last one by one
 * or by a gap that the guard takes (at most MAX_ALIVE_GAP, no pending resynchronisation: the
 * counts skipped are counted), or is the first since its tracking started again (a module
 * back, or booted), from an operational module. Its effect is
 * the Python path's: x_i and the input applied written into the roster's arrays, the module
 * answered. So is a module's heartbeat saying operational when the roster has it operational
 * (CiA 301's, every heartbeat time: the Python path's only effect is to count it accepted).
 * And, while `stale_quiet` says its rejection would not be reported, a STATE of another step
 * that passes every check of codec.decode (an answer that came after its step's time): the
 * Python path rejects it as stale, counted and kept in the guard's history, which C logs.
 * Every other frame (another kind, a rejected or unusual STATE, a heartbeat that changes the
 * module's NMT state) is handed back,
 * unread, in arrival order, for the Python path to take as it takes every frame: the
 * reference stays one, and C only ever does what it would have done.
 *
 * Out: SYNC, REF and GAIN packed (the DBC's generated code), sealed with the E2E CRC and
 * written in one call each, the values as the broadcaster decided them; a frame the socket
 * does not take at once goes the Python way (its retries and reports).
 *
 * POSIX (poll, recv, send); no heap; frames read but not yet taken wait in a queue.
 */
#ifndef THMAS_GATEWAY_H
#define THMAS_GATEWAY_H

#include <stdbool.h>
#include <stdint.h>

#define THMAS_LISTEN_MODULES 128u /* node-IDs 1..127, index 0 unused */
#define THMAS_LISTEN_QUEUE 256u
#define THMAS_LISTEN_RAW 72u /* struct canfd_frame */
#define THMAS_LISTEN_NONE 0xFFu
#define THMAS_STALE_LOG 64u /* RxGuard's history */

/* Why thmas_gateway_take returned. */
typedef enum {
    THMAS_LISTEN_DONE = 0,    /* every module in `want` answered */
    THMAS_LISTEN_ALL_LIVE,    /* the last of `waiting` answered (the caller's grace begins) */
    THMAS_GATEWAY_HAND_BACK,   /* a frame for the Python path: in `back` */
    THMAS_LISTEN_NOTHING,     /* nothing arrived in the time given */
    THMAS_LISTEN_LIMIT,       /* `limit` frames taken, or THMAS_LISTEN_MODULES answers */
    THMAS_LISTEN_CLOSED,      /* the other end of a socket pair is gone */
    THMAS_LISTEN_ERROR,       /* the socket failed (errno): for the caller's own read to say */
} thmas_listen_why_t;

/* a STATE of another step taken here (RxGuard's Rejected, STALE_STEP): its ID and data, its
   module and step, and the step expected (k mod 4096) */
typedef struct {
    uint32_t can_id;
    uint16_t module, k, expected;
    uint8_t data[8];
} thmas_stale_t;

typedef struct {
    /* configuration */
    int fd;
    uint16_t n_modules, id_offset;
    bool fd_network;        /* STATE is a CAN FD frame on this network */
    bool filtered;          /* keep only IDs in `keep` (a socket pair: python-can's filters) */
    uint8_t keep[2048 / 8]; /* standard IDs this handle keeps */
    double *x;              /* the roster's x (N doubles) */
    int8_t *n_prev;         /* the roster's inputs applied (N) */
    /* the DBC's ranges of the values sent, [lo, hi] in the order the senders take them */
    double sync_limits[3][2], ref_limits[4][2], gain_limits[5][2];
    /* the alive counter last taken of each module's STATE and whether a resynchronisation is
       pending (THMAS_LISTEN_NONE: none / no tracking): the receive guard's, mirrored */
    uint8_t last[THMAS_LISTEN_MODULES];
    uint8_t candidate[THMAS_LISTEN_MODULES];
    /* whether the roster has each module operational (its NMT state as last heard), mirrored */
    bool operational[THMAS_LISTEN_MODULES];
    /* whether a STATE of another step is taken here (the caller's: its rejection would go
       unreported, Gateway.stale_unreported) rather than handed back */
    bool stale_quiet;
    /* frames read but not taken, in arrival order */
    uint8_t queue[THMAS_LISTEN_QUEUE][THMAS_LISTEN_RAW];
    uint8_t size[THMAS_LISTEN_QUEUE];
    uint16_t head, count;
    /* the call's results: datagrams that were no frame (dropped), the modules that answered
       in C (in order: one frame each), the heartbeats taken, the frame handed back */
    uint32_t malformed;
    uint16_t answered[THMAS_LISTEN_MODULES];
    uint16_t n_answered;
    uint16_t n_heartbeats;
    uint16_t n_stale;     /* STATEs of another step taken */
    uint32_t alive_gaps;  /* alive counts skipped by the STATEs taken (RxGuard.alive_gaps) */
    uint8_t back[THMAS_LISTEN_RAW];
    uint8_t back_size;
    /* every STATE of another step taken here, over the handle's life: how many (modulo 2**32),
       the last THMAS_STALE_LOG of them at stale_log[i % THMAS_STALE_LOG] */
    uint32_t stale_total;
    thmas_stale_t stale_log[THMAS_STALE_LOG];
} thmas_gateway_t;

/* What a send did: written, or refused by the socket (errno set) or for a value outside the
   DBC (the Python path refuses it with its reason). */
typedef enum { THMAS_SENT = 0, THMAS_REFUSED, THMAS_OUT_OF_RANGE } thmas_sent_t;

uint32_t thmas_gateway_sizeof(void);
/* Set up the gateway's frames on `fd` for modules 1..n_modules (node-IDs id_offset + module);
   the caller then sets the roster's arrays (x, n_prev), the filter and the DBC's limits. */
bool thmas_gateway_init(thmas_gateway_t *l, int fd, uint16_t n_modules, uint16_t id_offset,
                        bool fd_network);
/* Take frames for step `k_wire` (k mod 4096) until a reason to stop (above): waits up to
   `timeout` s for the first frame when none is queued, then takes what is there, at most
   `limit`. `waiting` and `want` are bit sets over module ids (bit i: module i, two words). */
thmas_listen_why_t thmas_gateway_take(thmas_gateway_t *l, uint16_t k_wire, uint64_t *waiting,
                                     uint64_t *want, double timeout, uint32_t limit);

/* The senders take the values as the broadcaster's frames hold them (as doubles, each checked
   against the DBC's range as codec.encode checks it, then converted as it packs them). */
/* SYNC segment `segment` of step k (k mod 4096) with its 40-module active mask. */
thmas_sent_t thmas_send_sync(const thmas_gateway_t *l, double segment, double k,
                             double active_mask);
/* REF: x_L (float32 on the frame), m mod 256, sigma, the alive counter. */
thmas_sent_t thmas_send_ref(const thmas_gateway_t *l, double x_l, double m, double sigma,
                            double alive);
/* GAIN: k_fb (float32 on the frame), N, GAIN.TOPOLOGY's code, quantised, the alive counter. */
thmas_sent_t thmas_send_gain(const thmas_gateway_t *l, double k_fb, double n_followers,
                             double topology, double quantised, double alive);

#endif
