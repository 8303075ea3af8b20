/*
 * thmas_gateway: see thmas_gateway.h. The receive checks are RxGuard.accept's
 * (thmas_hil/protocol/rx.py) and codec.decode's for STATE, in their order; a frame that fails
 * one is handed back, so the Python path rejects, counts and reports it as it always does. The
 * frames out are codec.encode's: the DBC's ranges, its packing, the CRC in the last byte.
 */
#define _GNU_SOURCE /* ppoll */
#include "thmas_gateway.h"

#include <errno.h>
#include <poll.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include "thmas.h"
#include "thmas_board.h" /* thmas_frame_crc */
#include "thmas_formats.h"

#define EFF_FLAG 0x80000000u
#define RTR_FLAG 0x40000000u
#define ERR_FLAG 0x20000000u
#define CLASSIC_SIZE 16u
#define FD_SIZE 72u
#define MAX_ALIVE_GAP (THMAS_ALIVE_MODULO / 2u) /* rx.MAX_ALIVE_GAP */

uint32_t thmas_gateway_sizeof(void)
{
    return (uint32_t)sizeof(thmas_gateway_t);
}

bool thmas_gateway_init(thmas_gateway_t *l, int fd, uint16_t n_modules, uint16_t id_offset,
                        bool fd_network)
{
    if (n_modules < 1u || (uint32_t)id_offset + n_modules >= THMAS_LISTEN_MODULES) {
        return false;
    }
    memset(l, 0, sizeof *l);
    l->fd = fd;
    l->n_modules = n_modules;
    l->id_offset = id_offset;
    l->fd_network = fd_network;
    memset(l->last, THMAS_LISTEN_NONE, sizeof l->last);
    memset(l->candidate, THMAS_LISTEN_NONE, sizeof l->candidate);
    return true;
}

static void clear(uint64_t *set, uint16_t i)
{
    set[i / 64u] &= ~(1ull << (i % 64u));
}

static bool empty(const uint64_t *set)
{
    return set[0] == 0u && set[1] == 0u;
}

static uint32_t le32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static bool finite(float v)
{
    return v == v && v - v == 0.0f;
}

/* the module whose STATE this frame is, every check of codec.decode passed (format, ID,
   length, CRC, ranges; 0: none) */
static uint16_t state_decoded(const thmas_gateway_t *l, const uint8_t *raw, uint8_t size,
                              struct thmas_state_t *s)
{
    const uint32_t can_id = le32(raw);
    if (can_id & (EFF_FLAG | RTR_FLAG | ERR_FLAG)) {
        return 0;
    }
    const uint32_t rel = can_id - l->id_offset - THMAS_STATE_FRAME_ID;
    if (can_id < (uint32_t)l->id_offset + THMAS_STATE_FRAME_ID + 1u || rel > l->n_modules) {
        return 0;
    }
    if ((size == FD_SIZE) != l->fd_network || raw[4] != THMAS_STATE_LENGTH) {
        return 0;
    }
    const uint8_t *data = raw + 8;
    if (data[7] != thmas_frame_crc(can_id, data, THMAS_STATE_LENGTH, 7u)) {
        return 0;
    }
    (void)thmas_state_unpack(s, data, THMAS_STATE_LENGTH);
    if (!finite(s->x) || !thmas_state_x_is_in_range(s->x) || s->n_applied < -1 ||
        s->n_applied > 1) {
        return 0;
    }
    return (uint16_t)rel;
}

/* how far a decoded STATE of `module`, taken here as its answer, moves the alive counter on
   (0: it is not taken here): RxGuard.check's checks (the step; on by 1 .. MAX_ALIVE_GAP, no
   resynchronisation pending; the first since the tracking started again counts as on by 1)
   and Roster.on_state's (operational) */
static uint32_t state_taken(const thmas_gateway_t *l, uint16_t module,
                            const struct thmas_state_t *s, uint16_t k_wire)
{
    if (s->k != k_wire || !s->operational || l->candidate[module] != THMAS_LISTEN_NONE) {
        return 0u;
    }
    if (l->last[module] == THMAS_LISTEN_NONE) {
        return 1u; /* (no gap to count: RxGuard.check takes it as the tracking's first) */
    }
    const uint32_t on = (s->alive + THMAS_ALIVE_MODULO - l->last[module]) % THMAS_ALIVE_MODULO;
    return on <= MAX_ALIVE_GAP ? on : 0u;
}

/* a STATE of another step, rejected as RxGuard.check rejects it (counted, logged) */
static void stale_taken(thmas_gateway_t *l, const uint8_t *raw, uint16_t module,
                        const struct thmas_state_t *s, uint16_t k_wire)
{
    thmas_stale_t *e = &l->stale_log[l->stale_total % THMAS_STALE_LOG];
    e->can_id = le32(raw);
    e->module = module, e->k = s->k, e->expected = k_wire;
    memcpy(e->data, raw + 8, sizeof e->data);
    l->stale_total++;
    l->n_stale++;
}

/* whether this frame is a module's heartbeat saying operational (codec.decode's checks: a
   classic data frame, the ID, one byte) while the roster has the module operational: then
   Listener.take would only count it accepted (Roster.on_heartbeat changes nothing) */
static bool heartbeat_taken(const thmas_gateway_t *l, const uint8_t *raw, uint8_t size)
{
    const uint32_t can_id = le32(raw);
    const uint32_t rel = can_id - l->id_offset - THMAS_HEARTBEAT_FRAME_ID;
    return !(can_id & (EFF_FLAG | RTR_FLAG | ERR_FLAG)) && rel != 0u && rel <= l->n_modules &&
           size == CLASSIC_SIZE && raw[4] == THMAS_HEARTBEAT_LENGTH &&
           raw[8] == THMAS_HEARTBEAT_STATE_OPERATIONAL_CHOICE && l->operational[rel];
}

/* the queue's first frame is done with */
static void next(thmas_gateway_t *l)
{
    l->head = (uint16_t)((l->head + 1u) % THMAS_LISTEN_QUEUE);
    l->count--;
}

/* whether a datagram is a frame as SocketCAN gives it (pairbus.unpack) */
static bool a_frame(const uint8_t *raw, ssize_t size)
{
    return size == CLASSIC_SIZE ? raw[4] <= 8u : size == FD_SIZE && raw[4] <= 64u;
}

/* whether this handle keeps a frame (PairBus's filter; the kernel's filters are the kernel's) */
static bool kept(const thmas_gateway_t *l, const uint8_t *raw)
{
    const uint32_t can_id = le32(raw);
    if (!l->filtered) {
        return true;
    }
    const uint32_t id = can_id & 0x1FFFFFFFu;
    return !(can_id & EFF_FLAG) && id < 2048u && ((l->keep[id / 8u] >> (id % 8u)) & 1u);
}

/* read what the socket holds into the queue (waiting up to timeout s when it is empty), up to
   AT_ONCE datagrams a system call (recvmmsg: one call, not two, for the frame that came while
   the take was polling): why nothing more can be read (THMAS_LISTEN_NOTHING: all is read) */
#define AT_ONCE 32u
static thmas_listen_why_t fill(thmas_gateway_t *l, double timeout)
{
    if (l->count == 0u && timeout > 0.0) {
        struct pollfd p = {.fd = l->fd, .events = POLLIN};
        /* (to the microsecond: poll's milliseconds would make a 200 us wait for a silent
           module one of 1 ms, an overrun at any period under 1 ms) */
        const long ns = (long)((timeout < 1e6 ? timeout : 1e6) * 1e9);
        const struct timespec wait = {.tv_sec = ns / 1000000000L, .tv_nsec = ns % 1000000000L};
        if (ppoll(&p, 1, &wait, NULL) <= 0) {
            return THMAS_LISTEN_NOTHING; /* (EINTR too: the caller's signal handlers run) */
        }
    }
    uint8_t buf[AT_ONCE][THMAS_LISTEN_RAW + 1u]; /* (one byte more: a longer one is no frame) */
    struct iovec io[AT_ONCE];
    struct mmsghdr m[AT_ONCE];
    memset(m, 0, sizeof m); /* (set once: recvmmsg only writes each one's length and flags) */
    for (unsigned i = 0; i < AT_ONCE; i++) {
        io[i] = (struct iovec){.iov_base = buf[i], .iov_len = sizeof buf[i]};
        m[i].msg_hdr.msg_iov = &io[i];
        m[i].msg_hdr.msg_iovlen = 1;
    }
    while (l->count < THMAS_LISTEN_QUEUE) {
        const unsigned room = THMAS_LISTEN_QUEUE - l->count;
        const unsigned asked = room < AT_ONCE ? room : AT_ONCE;
        const int got = recvmmsg(l->fd, m, asked, MSG_DONTWAIT, NULL);
        if (got < 0) {
            return errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR
                       ? THMAS_LISTEN_NOTHING
                       : THMAS_LISTEN_ERROR;
        }
        for (int i = 0; i < got; i++) {
            const ssize_t size = (ssize_t)m[i].msg_len;
            if (size == 0) {
                return THMAS_LISTEN_CLOSED; /* (what a socket pair reads once its other end
                                               is gone, every time it is read) */
            }
            const bool frame = a_frame(buf[i], size);
            if (frame && !kept(l, buf[i])) {
                continue;
            }
            /* (a datagram that is no frame waits in its place, size 0: it is counted when the
               take reaches it, as PairBus.recv counts it when the Python path reads that far) */
            uint16_t slot = (uint16_t)((l->head + l->count) % THMAS_LISTEN_QUEUE);
            if (frame) {
                memcpy(l->queue[slot], buf[i], (size_t)size);
            }
            l->size[slot] = frame ? (uint8_t)size : 0u;
            l->count++;
        }
        if ((unsigned)got < asked) {
            return THMAS_LISTEN_NOTHING; /* (the socket emptied; an error after the datagrams
                                            read is the next call's) */
        }
    }
    return THMAS_LISTEN_NOTHING;
}

thmas_listen_why_t thmas_gateway_take(thmas_gateway_t *l, uint16_t k_wire, uint64_t *waiting,
                                     uint64_t *want, double timeout, uint32_t limit)
{
    l->malformed = 0u;
    l->n_answered = 0u;
    l->n_heartbeats = 0u;
    l->n_stale = 0u;
    l->alive_gaps = 0u;
    l->back_size = 0u;
    if (empty(want)) {
        return THMAS_LISTEN_DONE;
    }
    const bool live_left = !empty(waiting);
    uint32_t handled = 0u;
    bool drained = false;
    for (;;) {
        if (l->count == 0u) {
            /* (once a read emptied the socket, what comes later is the next call's) */
            thmas_listen_why_t end = drained ? THMAS_LISTEN_NOTHING
                                             : fill(l, handled == 0u ? timeout : 0.0);
            drained = l->count < THMAS_LISTEN_QUEUE;
            if (l->count == 0u) {
                return end;
            }
        }
        if (handled == limit || l->n_answered == THMAS_LISTEN_MODULES) {
            return THMAS_LISTEN_LIMIT; /* (a module may answer more than once: its table is full) */
        }
        const uint8_t *raw = l->queue[l->head];
        const uint8_t size = l->size[l->head];
        const bool beat = size != 0u && heartbeat_taken(l, raw, size);
        if (size == 0u || beat) {
            l->malformed += size == 0u;
            l->n_heartbeats += beat;
            next(l);
            handled += beat;
            continue;
        }
        struct thmas_state_t s;
        const uint16_t module = state_decoded(l, raw, size, &s);
        const bool stale = module != 0u && s.k != k_wire && l->stale_quiet;
        const uint32_t on = module != 0u && !stale ? state_taken(l, module, &s, k_wire) : 0u;
        const bool taken = on != 0u;
        if (stale) {
            stale_taken(l, raw, module, &s, k_wire);
        } else if (!taken) {
            memcpy(l->back, raw, size);
            l->back_size = size;
        } else {
            l->last[module] = s.alive;
            l->alive_gaps += on - 1u;
            l->x[module - 1u] = (double)s.x;
            l->n_prev[module - 1u] = s.n_applied;
            l->answered[l->n_answered++] = module;
            clear(waiting, module);
            clear(want, module);
        }
        next(l);
        handled++;
        if (!taken && !stale) {
            return THMAS_GATEWAY_HAND_BACK;
        }
        if (empty(want)) {
            return THMAS_LISTEN_DONE;
        }
        if (live_left && empty(waiting)) {
            return THMAS_LISTEN_ALL_LIVE;
        }
    }
}

/* -- frames out (codec.encode) ------------------------------------------------------------- */
/* the gateway's frame of DBC frame ID `base`, packed in data[0..7], sealed and written as
   SocketCAN takes it (pairbus.pack): CAN FD with bit rate switching on a CAN FD network */
static thmas_sent_t put(const thmas_gateway_t *l, uint32_t base, uint8_t *data)
{
    const uint32_t id = base + l->id_offset;
    data[7] = thmas_frame_crc(id, data, 8u, 7u);
    uint8_t raw[FD_SIZE] = {0};
    const bool fd = l->fd_network && thmas_network_format(base);
    raw[0] = (uint8_t)id, raw[1] = (uint8_t)(id >> 8);
    raw[4] = 8u;
    raw[5] = fd ? 0x01u : 0x00u; /* CANFD_BRS */
    memcpy(raw + 8, data, 8u);
    const size_t size = fd ? FD_SIZE : CLASSIC_SIZE;
    return send(l->fd, raw, size, MSG_DONTWAIT) == (ssize_t)size ? THMAS_SENT : THMAS_REFUSED;
}

/* codec.encode's range check, on the values as given (doubles; NaN is outside) */
static bool within(const double (*limits)[2], const double *values, unsigned n)
{
    for (unsigned i = 0; i < n; i++) {
        if (!(limits[i][0] <= values[i] && values[i] <= limits[i][1])) {
            return false;
        }
    }
    return true;
}

thmas_sent_t thmas_send_sync(const thmas_gateway_t *l, double segment, double k,
                             double active_mask)
{
    const double v[] = {segment, k, active_mask};
    if (!within(l->sync_limits, v, 3u)) {
        return THMAS_OUT_OF_RANGE;
    }
    struct thmas_sync_t s = {.segment = (uint8_t)segment, .k = (uint16_t)k,
                             .active_mask = (uint64_t)active_mask};
    uint8_t data[8];
    (void)thmas_sync_pack(data, &s, sizeof data);
    return put(l, THMAS_SYNC_FRAME_ID, data);
}

thmas_sent_t thmas_send_ref(const thmas_gateway_t *l, double x_l, double m, double sigma,
                            double alive)
{
    const double v[] = {x_l, m, sigma, alive};
    if (!within(l->ref_limits, v, 4u)) {
        return THMAS_OUT_OF_RANGE;
    }
    struct thmas_ref_t s = {.x_l = (float)x_l, .m = (uint8_t)m, .sigma = (uint16_t)sigma,
                            .alive = (uint8_t)alive};
    uint8_t data[8];
    (void)thmas_ref_pack(data, &s, sizeof data);
    return put(l, THMAS_REF_FRAME_ID, data);
}

thmas_sent_t thmas_send_gain(const thmas_gateway_t *l, double k_fb, double n_followers,
                             double topology, double quantised, double alive)
{
    const double v[] = {k_fb, n_followers, topology, quantised, alive};
    if (!within(l->gain_limits, v, 5u)) {
        return THMAS_OUT_OF_RANGE;
    }
    struct thmas_gain_t s = {.k_fb = (float)k_fb, .n_followers = (uint16_t)n_followers,
                             .topology = (uint8_t)topology, .quantised = (uint8_t)quantised,
                             .alive = (uint8_t)alive};
    uint8_t data[8];
    (void)thmas_gain_pack(data, &s, sizeof data);
    return put(l, THMAS_GAIN_FRAME_ID, data);
}
