/*
 * thmas_board: see thmas_board.h. Each function mirrors the one of firmware_model/board.py
 * (or thmas_hil/protocol/rx.py, codec.py) whose name it carries in its comment.
 */
#include "thmas_board.h"

#include "thmas.h"
#include "thmas_formats.h"
#include "thmas_topology.h"

#define NONE8 0xFFu
#define LEADER 0u
#define MAX_ALIVE_GAP (THMAS_ALIVE_MODULO / 2u)

/* -- E2E check (thmas_hil/protocol/e2e.py) ------------------------------------------------- */
static uint8_t crc_step(uint8_t crc, uint8_t byte)
{
    crc = (uint8_t)(crc ^ byte);
    for (int bit = 0; bit < 8; bit++) {
        unsigned shifted = (unsigned)crc << 1;
        crc = (uint8_t)((crc & 0x80u) ? (shifted ^ 0x1Du) : shifted);
    }
    return crc;
}

uint8_t thmas_frame_crc(uint32_t id, const uint8_t *data, uint8_t len, uint8_t crc_byte)
{
    uint8_t crc = 0xFFu;
    crc = crc_step(crc, (uint8_t)(id & 0xFFu));
    crc = crc_step(crc, (uint8_t)((id >> 8) & 0xFFu));
    for (uint8_t i = 0; i < len; i++) {
        if (i != crc_byte) {
            crc = crc_step(crc, data[i]);
        }
    }
    return (uint8_t)(crc ^ 0xFFu);
}

/* -- frames out (codec.encode) ------------------------------------------------------------- */
static uint16_t node_of(const thmas_board_t *b)
{
    return (uint16_t)(b->id_offset + b->module);
}

/* codec.encode: one of the board's frames (DBC frame ID `base`, + its node-ID), its E2E CRC
   in the last byte where it has one, CAN FD on a CAN FD network where the DBC says so */
static void transmit(thmas_board_t *b, uint32_t base, uint8_t *data, uint8_t len)
{
    uint32_t id = base + node_of(b);
    if (thmas_protected(base)) {
        data[len - 1u] = thmas_frame_crc(id, data, len, (uint8_t)(len - 1u));
    }
    b->hw.send(b->hw.ctx, id, data, len, b->fd && thmas_network_format(base));
}

/* board._on_the_wire: the state a heartbeat says (safe state is operational: STATE goes on) */
static uint8_t on_the_wire(uint8_t state)
{
    return state == THMAS_SAFE ? (uint8_t)THMAS_OPERATIONAL : state;
}

/* objects.error_register: 1001h while a fault lasts (bit 0 generic, bit 4 communication) */
static uint8_t error_register(uint16_t fault)
{
    if (fault == THMAS_FAULT_NONE) {
        return 0u;
    }
    return (uint8_t)(0x01u | ((fault >> 12) == 0x8u ? 0x10u : 0u));
}

/* board._heartbeat: CiA 301 boot-up / heartbeat (no CRC: CANopen's own frame) */
static void send_heartbeat(thmas_board_t *b, uint8_t state, double now)
{
    uint8_t data[THMAS_HEARTBEAT_LENGTH] = {on_the_wire(state)};
    b->last_heartbeat = now;
    transmit(b, THMAS_HEARTBEAT_FRAME_ID, data, sizeof data);
}

/* board._emcy */
static void send_emcy(thmas_board_t *b)
{
    struct thmas_emcy_t s = {0};
    uint8_t data[THMAS_EMCY_LENGTH];
    b->alive_emcy = (uint8_t)((b->alive_emcy + 1u) % THMAS_ALIVE_MODULO);
    s.error_code = b->fault;
    s.error_register = error_register(b->fault);
    s.nmt_state = b->nmt;
    s.k = b->k_wire;
    s.alive = b->alive_emcy;
    (void)thmas_emcy_pack(data, &s, sizeof data);
    transmit(b, THMAS_EMCY_FRAME_ID, data, sizeof data);
}

/* board._state */
static void send_state(thmas_board_t *b, uint16_t k)
{
    struct thmas_state_t s = {0};
    uint8_t data[THMAS_STATE_LENGTH];
    b->alive_state = (uint8_t)((b->alive_state + 1u) % THMAS_ALIVE_MODULO);
    s.x = (float)b->hw.read_state(b->hw.ctx);
    s.k = k;
    s.n_applied = b->n_applied;
    s.operational = b->nmt == THMAS_OPERATIONAL;
    s.safe = b->nmt == THMAS_SAFE;
    s.fault = b->fault != THMAS_FAULT_NONE;
    s.alive = b->alive_state;
    (void)thmas_state_pack(data, &s, sizeof data);
    transmit(b, THMAS_STATE_FRAME_ID, data, sizeof data);
}

/* -- life cycle ------------------------------------------------------------------------------ */
bool thmas_board_init(thmas_board_t *b, uint16_t module, uint16_t n_modules, uint16_t id_offset,
                      double watchdog, double heartbeat, bool autostart, bool fd, thmas_hw_t hw)
{
    if (n_modules < 1u || module < 1u || module > n_modules ||
        (uint32_t)id_offset + n_modules > THMAS_MAX_MODULES || !(watchdog >= 0.0005) ||
        !(watchdog < 65.5355) || !(heartbeat >= 0.0) || !(heartbeat < 65.5355)) {
        return false;
    }
    *b = (thmas_board_t){0};
    b->module = module;
    b->n_modules = n_modules;
    b->id_offset = id_offset;
    b->watchdog_ms = b->watchdog_ms0 = (uint16_t)(watchdog * 1000.0 + 0.5); /* board.ms */
    b->heartbeat_ms = b->heartbeat_ms0 = (uint16_t)(heartbeat * 1000.0 + 0.5);
    b->autostart = autostart;
    b->fd = fd;
    b->hw = hw;
    b->nmt = THMAS_BOOT_UP;
    b->quantised = true;
    b->topology = THMAS_GAIN_TOPOLOGY_RING_CHOICE;
    b->expect_k = -1;
    b->sync_candidate = -1;
    b->last_sync_k = -1;
    b->alive_ref = b->alive_gain = b->cand_ref = b->cand_gain = NONE8;
    for (uint32_t i = 0; i <= THMAS_MAX_MODULES; i++) {
        b->alive_st[i] = b->cand_st[i] = NONE8;
        b->alive_em[i] = b->cand_em[i] = NONE8;
    }
    return true;
}

uint32_t thmas_board_size(void)
{
    return (uint32_t)sizeof(thmas_board_t);
}

uint8_t thmas_board_nmt(const thmas_board_t *b)
{
    return b->nmt;
}

int32_t thmas_board_step(const thmas_board_t *b)
{
    return (int32_t)b->steps_begun - 1;
}

uint16_t thmas_board_fault(const thmas_board_t *b)
{
    return b->fault;
}

bool thmas_board_fed(const thmas_board_t *b, double *at)
{
    *at = b->last_sync;
    return b->have_last_sync;
}

const thmas_counters_t *thmas_board_counters(const thmas_board_t *b)
{
    return &b->counters;
}

/* board._enter: a heartbeat when CANopen sees another state, an EMCY when the fault changed */
static void enter(thmas_board_t *b, uint8_t state, uint16_t fault, double now)
{
    uint8_t seen = on_the_wire(b->nmt);
    uint16_t had = b->fault;
    b->nmt = state;
    b->fault = fault;
    b->pending = false;
    if (state != THMAS_OPERATIONAL) {
        b->n_applied = 0;
        if (state == THMAS_SAFE || state == THMAS_STOPPED) {
            b->hw.enter_safe(b->hw.ctx);
        }
    }
    if (on_the_wire(state) != seen) {
        send_heartbeat(b, state, now);
    }
    if (fault != had) {
        send_emcy(b);
    }
}

/* board.carried: STATE can carry the measured state (the DBC's range, in float32) */
static bool carried(thmas_board_t *b)
{
    return thmas_state_x_is_in_range((float)b->hw.read_state(b->hw.ctx));
}

/* board.boot */
void thmas_board_boot(thmas_board_t *b, double now)
{
    b->seg_have = 0;
    b->pending = false;
    b->expect_k = -1;
    b->last_sync = now;
    b->have_last_sync = true;
    send_heartbeat(b, THMAS_BOOT_UP, now);
    b->nmt = b->autostart ? THMAS_OPERATIONAL : THMAS_PRE_OPERATIONAL;
    send_heartbeat(b, b->nmt, now);
}

/* board.tick */
void thmas_board_tick(thmas_board_t *b, double now)
{
    if (b->nmt == THMAS_OPERATIONAL && b->have_last_sync &&
        now - b->last_sync > (double)b->watchdog_ms / 1000.0) {
        b->counters.watchdog_trips++;
        enter(b, THMAS_SAFE, THMAS_FAULT_SYNC_WATCHDOG, now);
    } else if (b->heartbeat_ms != 0u &&
               now - b->last_heartbeat >= (double)b->heartbeat_ms / 1000.0) {
        send_heartbeat(b, b->nmt, now);
    }
}

/* board._command: a state commanded (NMT, SAFE): the gateway is alive; already there, a
   repeated command changes nothing mid-step */
static void command_state(thmas_board_t *b, uint8_t target, double now)
{
    b->last_sync = now;
    b->have_last_sync = true;
    if (target != b->nmt) {
        enter(b, target, THMAS_FAULT_NONE, now);
    }
}

/* board._on_nmt */
static void on_nmt(thmas_board_t *b, uint8_t command, double now)
{
    uint8_t target;
    if (command == THMAS_CMD_RESET_NODE || command == THMAS_CMD_RESET_COMM) {
        /* the objects back to their power-on values: 1017h on either, 2003h on a node reset */
        b->heartbeat_ms = b->heartbeat_ms0;
        if (command == THMAS_CMD_RESET_NODE) {
            b->watchdog_ms = b->watchdog_ms0;
        }
        thmas_board_boot(b, now);
        return;
    }
    if (command == THMAS_CMD_START && b->fault == THMAS_FAULT_STATE_RANGE && !carried(b)) {
        b->last_sync = now; /* still out of range: stays in safe state, says so again */
        b->have_last_sync = true;
        send_emcy(b);
        return;
    }
    if (command == THMAS_CMD_START) {
        b->expect_k = -1; /* a (re)started gateway may count from anywhere */
    }
    switch (command) {
    case THMAS_CMD_START: target = THMAS_OPERATIONAL; break;
    case THMAS_CMD_STOP: target = THMAS_STOPPED; break;
    default: target = THMAS_PRE_OPERATIONAL; break;
    }
    command_state(b, target, now);
}

/* -- the object dictionary (objects.OBJECTS, objects.sdo_answer) ---------------------------- */
#define PRODUCT_CODE 0x534D4854u
#define REVISION 0x00020000u
#define ABORT_COMMAND 0x05040001u
#define ABORT_READ_ONLY 0x06010002u
#define ABORT_NO_OBJECT 0x06020000u
#define ABORT_LENGTH 0x06070010u
#define ABORT_NO_SUBINDEX 0x06090011u
#define ABORT_VALUE_LOW 0x06090032u

typedef struct {
    uint16_t index;
    uint8_t subindex, size;
    bool writable;
} object_t;

static const object_t OBJECTS[] = {
    {0x1000u, 0u, 4u, false}, {0x1001u, 0u, 1u, false}, {0x1017u, 0u, 2u, true},
    {0x1018u, 0u, 1u, false}, {0x1018u, 1u, 4u, false}, {0x1018u, 2u, 4u, false},
    {0x1018u, 3u, 4u, false}, {0x1018u, 4u, 4u, false}, {0x2000u, 0u, 4u, false},
    {0x2001u, 0u, 2u, false}, {0x2002u, 0u, 1u, false}, {0x2003u, 0u, 2u, true},
};
#define N_OBJECTS (sizeof OBJECTS / sizeof OBJECTS[0])

/* board._read */
static uint32_t read_object(thmas_board_t *b, uint16_t index, uint8_t subindex)
{
    union {
        float f;
        uint32_t u;
    } x;
    switch (((uint32_t)index << 8) | subindex) {
    case 0x100100u: return error_register(b->fault);
    case 0x101700u: return b->heartbeat_ms;
    case 0x101800u: return 4u;
    case 0x101802u: return PRODUCT_CODE;
    case 0x101803u: return REVISION;
    case 0x101804u: return node_of(b);
    case 0x200000u: x.f = (float)b->hw.read_state(b->hw.ctx); return x.u;
    case 0x200100u: return b->fault;
    case 0x200200u: return b->nmt;
    case 0x200300u: return b->watchdog_ms;
    default: return 0u; /* 1000h device type, 1018h.1 vendor-ID */
    }
}

static void sdo_send(thmas_board_t *b, uint8_t command, const struct thmas_sdo_request_t *r,
                     uint32_t data)
{
    struct thmas_sdo_response_t s = {command, r->index, r->subindex, data};
    uint8_t out[THMAS_SDO_RESPONSE_LENGTH];
    (void)thmas_sdo_response_pack(out, &s, sizeof out);
    transmit(b, THMAS_SDO_RESPONSE_FRAME_ID, out, sizeof out);
}

/* objects.sdo_answer: expedited upload and download */
static void on_sdo(thmas_board_t *b, const struct thmas_sdo_request_t *r)
{
    uint8_t cs = (uint8_t)(r->command & 0xE0u);
    const object_t *o = NULL;
    bool known = false;
    if ((cs != 0x40u && cs != 0x20u) || (cs == 0x20u && !(r->command & 0x02u))) {
        sdo_send(b, 0x80u, r, ABORT_COMMAND);
        return;
    }
    for (size_t i = 0; i < N_OBJECTS; i++) {
        known = known || OBJECTS[i].index == r->index;
        if (OBJECTS[i].index == r->index && OBJECTS[i].subindex == r->subindex) {
            o = &OBJECTS[i];
        }
    }
    if (o == NULL) {
        sdo_send(b, 0x80u, r, known ? ABORT_NO_SUBINDEX : ABORT_NO_OBJECT);
        return;
    }
    uint32_t mask = o->size == 4u ? 0xFFFFFFFFu : ((1u << (8u * o->size)) - 1u);
    if (cs == 0x40u) {
        sdo_send(b, (uint8_t)(0x43u | ((4u - o->size) << 2)), r,
                 read_object(b, r->index, r->subindex) & mask);
        return;
    }
    if (!o->writable) {
        sdo_send(b, 0x80u, r, ABORT_READ_ONLY);
        return;
    }
    if ((r->command & 0x01u) && 4u - ((r->command >> 2) & 0x03u) != o->size) {
        sdo_send(b, 0x80u, r, ABORT_LENGTH);
        return;
    }
    uint16_t value = (uint16_t)(r->data & mask);
    if (r->index == 0x1017u) {
        b->heartbeat_ms = value;
    } else if (value == 0u) { /* the watchdog, 2003h */
        sdo_send(b, 0x80u, r, ABORT_VALUE_LOW);
        return;
    } else {
        b->watchdog_ms = value;
    }
    sdo_send(b, 0x60u, r, 0u);
}

/* -- the step -------------------------------------------------------------------------------- */
/* board._apply: the plant moves (eq. 2), n_i = sign(applied) is reported next step */
static void apply(thmas_board_t *b, double applied)
{
    b->hw.apply_input(b->hw.ctx, applied, b->k_abs);
    b->n_applied = (int8_t)((applied > 0.0) - (applied < 0.0));
    b->k_abs++;
}

/* follower.follower_input for one follower: u_i = -k_fb sum_j a_ij (x_i - x_j) (eq. 23),
   adding the in-neighbours in ring order, or n_i = sign(u_i) (eq. 30) when quantised */
static double follower_input(double own, const double *heard, uint8_t n, double k_fb,
                             bool quantised)
{
    double d = heard[0] - own;
    for (uint8_t c = 1; c < n; c++) {
        d += heard[c] - own;
    }
    d *= k_fb;
    if (quantised) {
        return (double)((d > 0.0) - (d < 0.0));
    }
    return d;
}

/* board._try_compute */
static void try_compute(thmas_board_t *b)
{
    double heard[3] = {0.0, 0.0, 0.0};
    for (uint8_t c = 0; c < b->n_heard; c++) {
        if (b->heard[c] != LEADER && !b->got[c]) {
            return;
        }
        heard[c] = b->heard[c] == LEADER ? (double)b->x_leader : (double)b->value[c];
    }
    b->pending = false;
    apply(b, follower_input(b->hw.read_state(b->hw.ctx), heard, b->n_heard, (double)b->k_fb,
                            b->quantised));
}

/* the board's place in the step's active set (bits of the SYNC segments, module 40 s + j + 1) */
typedef struct {
    uint32_t count, pos; /* how many are active; the board's position among them */
    bool member;
} active_t;

static active_t active_of(const thmas_board_t *b, uint16_t n_segments)
{
    active_t a = {0};
    for (uint16_t s = 0; s < n_segments; s++) {
        uint64_t mask = b->seg_mask[s];
        for (uint16_t j = 0; mask != 0u; j++, mask >>= 1) {
            if (mask & 1u) {
                if ((uint16_t)(s * THMAS_MASK_BITS + j + 1u) == b->module) {
                    a.member = true;
                    a.pos = a.count;
                }
                a.count++;
            }
        }
    }
    return a;
}

/* the module id at position p (0-based) of the step's active set */
static uint16_t id_at(const thmas_board_t *b, uint16_t n_segments, uint32_t p)
{
    uint32_t seen = 0;
    for (uint16_t s = 0; s < n_segments; s++) {
        uint64_t mask = b->seg_mask[s];
        for (uint16_t j = 0; mask != 0u; j++, mask >>= 1) {
            if ((mask & 1u) && seen++ == p) {
                return (uint16_t)(s * THMAS_MASK_BITS + j + 1u);
            }
        }
    }
    return LEADER;
}

/* topology.heard_by: the in-neighbours of the board's position, in summation order
   (thmas_topology.h's positions, as module ids) */
static uint8_t heard_by(const thmas_board_t *b, const active_t *a, uint16_t n_segments,
                        uint16_t *out)
{
    uint32_t pos[THMAS_MAX_HEARD] = {THMAS_HEARD_LEADER, 0u, 0u};
    uint32_t n = thmas_heard(b->topology, a->count, a->pos, pos);
    for (uint32_t c = 0; c < n; c++) {
        out[c] = pos[c] == THMAS_HEARD_LEADER ? LEADER : id_at(b, n_segments, pos[c]);
    }
    return (uint8_t)n;
}

/* board._begin_step */
static void begin_step(thmas_board_t *b, uint16_t k, uint16_t n_segments, double now)
{
    if (b->pending) { /* the last step's neighbours never all arrived */
        b->counters.neighbour_missing++;
        b->pending = false;
        apply(b, 0.0);
    }
    b->k_wire = k;
    b->steps_begun++;
    if (b->nmt != THMAS_OPERATIONAL && b->nmt != THMAS_SAFE) {
        return; /* pre-operational and stopped boards send no process data */
    }
    b->counters.steps++;
    if (carried(b)) {
        send_state(b, k);
    } else if (b->fault != THMAS_FAULT_STATE_RANGE) { /* a fault: said by EMCY, no STATE */
        b->counters.out_of_range++;
        enter(b, THMAS_SAFE, THMAS_FAULT_STATE_RANGE, now);
    }
    active_t a = active_of(b, n_segments);
    if (b->nmt == THMAS_OPERATIONAL && a.member && b->have_k_fb && b->have_x_leader) {
        b->n_heard = heard_by(b, &a, n_segments, b->heard);
        for (uint8_t c = 0; c < b->n_heard; c++) {
            b->got[c] = false;
        }
        b->pend_k = k;
        b->pending = true;
        b->counters.active_steps++;
        try_compute(b);
    } else {
        b->n_applied = 0;
        b->k_abs++;
    }
}

/* board._on_sync */
static void on_sync(thmas_board_t *b, const struct thmas_sync_t *seg, double now)
{
    uint16_t n_segments = (uint16_t)((b->n_modules + THMAS_MASK_BITS - 1u) / THMAS_MASK_BITS);
    uint16_t count = 0;
    if (b->seg_have != 0u && b->seg_k != seg->k) {
        b->seg_have = 0;
    }
    if (b->seg_have == 0u) {
        b->seg_k = seg->k;
    }
    b->seg_have = (uint16_t)(b->seg_have | (1u << seg->segment));
    b->seg_mask[seg->segment] = seg->active_mask;
    for (uint16_t s = 0; s < THMAS_SEGMENTS_MAX; s++) {
        if (((unsigned)b->seg_have >> s) & 1u) {
            count++;
        }
    }
    if (count < n_segments) {
        return;
    }
    uint16_t have = b->seg_have;
    b->seg_have = 0;
    if (have != (uint16_t)((1u << n_segments) - 1u)) {
        b->counters.segments_out_of_order++;
        return;
    }
    bool resync = b->sync_candidate >= 0 &&
                  seg->k == (uint16_t)(((uint32_t)b->sync_candidate + 1u) % THMAS_K_MODULO);
    if (b->expect_k >= 0 && seg->k != (uint16_t)b->expect_k && !resync) {
        /* not the next step: a forged or stray SYNC, unless the next one follows on from it */
        b->sync_candidate = seg->k;
        b->counters.sync_rejected++;
        return;
    }
    b->sync_candidate = -1;
    b->expect_k = (int32_t)((seg->k + 1u) % THMAS_K_MODULO);
    b->last_sync = now;
    b->have_last_sync = true;
    begin_step(b, seg->k, n_segments, now);
}

/* board._on_state */
static void on_state(thmas_board_t *b, uint16_t module, const struct thmas_state_t *st)
{
    if (!b->pending || module == b->module) {
        return;
    }
    for (uint8_t c = 0; c < b->n_heard; c++) {
        if (b->heard[c] == module) {
            if (st->k != b->pend_k) {
                b->counters.ignored_states++;
                return;
            }
            b->got[c] = true;
            b->value[c] = st->x;
            try_compute(b);
            return;
        }
    }
}

/* -- receive checks (protocol/rx.py RxGuard.accept, codec.decode) --------------------------- */
static bool finite(float v)
{
    return v == v && v - v == 0.0f;
}

/* the alive-counter rule of RxGuard.accept: repeated, stale (unless the next follows on) */
static thmas_rx_t check_alive(thmas_board_t *b, uint8_t *last, uint8_t *cand, uint8_t alive)
{
    if (*last != NONE8) {
        uint8_t step = (uint8_t)((alive - *last + THMAS_ALIVE_MODULO) % THMAS_ALIVE_MODULO);
        bool resync = *cand == (uint8_t)((alive + THMAS_ALIVE_MODULO - 1u) % THMAS_ALIVE_MODULO);
        *cand = NONE8;
        if (step == 0u) {
            return THMAS_RX_REPEATED_ALIVE;
        }
        if (step > MAX_ALIVE_GAP && !resync) {
            *cand = alive;
            return THMAS_RX_STALE_ALIVE;
        }
        if (!resync) {
            b->counters.alive_gaps += step - 1u;
        }
    }
    *last = alive;
    return THMAS_RX_OK;
}

static thmas_rx_t reject(thmas_board_t *b, thmas_rx_t why)
{
    b->counters.rejected[why]++;
    return why;
}

/* the frames of one system, by the ID layout of the DBC (ThmasIdLayout): which one `id` is
   (its base ID) and, for per-module frames, whose (codec._by_id) */
typedef struct {
    uint32_t base;
    uint16_t module;
} frame_of_t;

static const uint32_t PER_NODE[] = {THMAS_EMCY_FRAME_ID, THMAS_STATE_FRAME_ID,
                                    THMAS_SDO_RESPONSE_FRAME_ID, THMAS_SDO_REQUEST_FRAME_ID,
                                    THMAS_HEARTBEAT_FRAME_ID};

static bool frame_of(const thmas_board_t *b, uint32_t id, frame_of_t *out)
{
    out->module = 0;
    out->base = id;
    if (id == THMAS_NMT_FRAME_ID) { /* fixed: every network's */
        return true;
    }
    if (id < b->id_offset) {
        return false;
    }
    uint32_t rel = id - b->id_offset;
    for (size_t i = 0; i < sizeof PER_NODE / sizeof PER_NODE[0]; i++) {
        if (rel >= PER_NODE[i] + 1u && rel <= PER_NODE[i] + b->n_modules) {
            out->module = (uint16_t)(rel - PER_NODE[i]);
            out->base = PER_NODE[i];
            return true;
        }
    }
    out->base = rel;
    return rel == THMAS_SYNC_FRAME_ID || rel == THMAS_REF_FRAME_ID ||
           rel == THMAS_GAIN_FRAME_ID || rel == THMAS_SAFE_FRAME_ID;
}

static uint8_t length_of(uint32_t base)
{
    switch (base) {
    case THMAS_NMT_FRAME_ID: return THMAS_NMT_LENGTH;
    case THMAS_EMCY_FRAME_ID: return THMAS_EMCY_LENGTH;
    case THMAS_STATE_FRAME_ID: return THMAS_STATE_LENGTH;
    case THMAS_SYNC_FRAME_ID: return THMAS_SYNC_LENGTH;
    case THMAS_REF_FRAME_ID: return THMAS_REF_LENGTH;
    case THMAS_GAIN_FRAME_ID: return THMAS_GAIN_LENGTH;
    case THMAS_SAFE_FRAME_ID: return THMAS_SAFE_LENGTH;
    case THMAS_HEARTBEAT_FRAME_ID: return THMAS_HEARTBEAT_LENGTH;
    default: return THMAS_SDO_REQUEST_LENGTH; /* both SDO frames */
    }
}

/* the frames with an E2E CRC (a CRC signal in the DBC): the project's own and EMCY */
static bool nmt_state_choice(uint32_t v, bool safe_too)
{
    return v == THMAS_BOOT_UP || v == THMAS_STOPPED || v == THMAS_OPERATIONAL ||
           v == THMAS_PRE_OPERATIONAL || (safe_too && v == THMAS_SAFE);
}

static bool fault_choice(uint32_t v)
{
    return v == THMAS_EMCY_ERROR_CODE_NONE_CHOICE || v == THMAS_EMCY_ERROR_CODE_PLANT_FAULT_CHOICE ||
           v == THMAS_EMCY_ERROR_CODE_SYNC_WATCHDOG_CHOICE ||
           v == THMAS_EMCY_ERROR_CODE_BAD_FRAME_CHOICE ||
           v == THMAS_EMCY_ERROR_CODE_NEIGHBOUR_MISSING_CHOICE ||
           v == THMAS_EMCY_ERROR_CODE_STATE_RANGE_CHOICE;
}

/* the frames a board takes but only counts: another node's EMCY, heartbeat, SDO traffic */
static thmas_rx_t rx_other(thmas_board_t *b, const frame_of_t *fr, const thmas_frame_t *f)
{
    if (fr->base == THMAS_EMCY_FRAME_ID) {
        struct thmas_emcy_t s;
        (void)thmas_emcy_unpack(&s, f->data, f->len);
        if (!nmt_state_choice(s.nmt_state, true) || !fault_choice(s.error_code)) {
            return reject(b, THMAS_RX_OUT_OF_RANGE);
        }
        thmas_rx_t why = check_alive(b, &b->alive_em[fr->module], &b->cand_em[fr->module],
                                     s.alive);
        if (why != THMAS_RX_OK) {
            return reject(b, why);
        }
    } else if (fr->base == THMAS_HEARTBEAT_FRAME_ID) {
        if (!nmt_state_choice(f->data[0], false)) {
            return reject(b, THMAS_RX_OUT_OF_RANGE);
        }
    }
    b->counters.accepted++;
    return THMAS_RX_OK;
}

/* NMT and SAFE (the commands) and SYNC */
/* a SYNC's values within the DBC */
static bool sync_in_range(const struct thmas_sync_t *s)
{
    return s->segment < THMAS_SEGMENTS_MAX && s->active_mask <= 0xFFFFFFFFFFull;
}

static thmas_rx_t rx_command(thmas_board_t *b, const frame_of_t *fr, const thmas_frame_t *f,
                             double now)
{
    if (fr->base == THMAS_NMT_FRAME_ID) {
        struct thmas_nmt_t s;
        (void)thmas_nmt_unpack(&s, f->data, f->len);
        if (s.node > THMAS_MAX_MODULES ||
            !(s.command == THMAS_CMD_START || s.command == THMAS_CMD_STOP ||
              s.command == THMAS_CMD_PREOP || s.command == THMAS_CMD_RESET_NODE ||
              s.command == THMAS_CMD_RESET_COMM)) {
            return reject(b, THMAS_RX_OUT_OF_RANGE);
        }
        b->counters.accepted++;
        if (s.node == 0u || s.node == node_of(b)) {
            on_nmt(b, s.command, now);
        }
    } else if (fr->base == THMAS_SAFE_FRAME_ID) {
        struct thmas_safe_t s;
        (void)thmas_safe_unpack(&s, f->data, f->len);
        if (s.target > THMAS_MAX_MODULES) {
            return reject(b, THMAS_RX_OUT_OF_RANGE);
        }
        b->counters.accepted++;
        if (s.target == 0u || s.target == b->module) {
            command_state(b, THMAS_SAFE, now);
        }
    } else {
        struct thmas_sync_t s;
        (void)thmas_sync_unpack(&s, f->data, f->len);
        if (!sync_in_range(&s)) {
            return reject(b, THMAS_RX_OUT_OF_RANGE);
        }
        b->counters.accepted++;
        b->last_sync_k = s.k;
        on_sync(b, &s, now);
    }
    return THMAS_RX_OK;
}

/* REF and GAIN */
static thmas_rx_t rx_parameters(thmas_board_t *b, const frame_of_t *fr, const thmas_frame_t *f,
                                double now)
{
    thmas_rx_t why;
    if (fr->base == THMAS_REF_FRAME_ID) {
        struct thmas_ref_t s;
        (void)thmas_ref_unpack(&s, f->data, f->len);
        if (!finite(s.x_l)) {
            return reject(b, THMAS_RX_NON_FINITE);
        }
        if (!thmas_ref_x_l_is_in_range(s.x_l) || s.sigma < 1u || s.sigma > 512u) {
            return reject(b, THMAS_RX_OUT_OF_RANGE);
        }
        why = check_alive(b, &b->alive_ref, &b->cand_ref, s.alive);
        if (why != THMAS_RX_OK) {
            return reject(b, why);
        }
        b->counters.accepted++;
        b->x_leader = s.x_l;
        b->have_x_leader = true;
        b->last_sync = now; /* the gateway is alive (it repeats REF while it waits) */
        b->have_last_sync = true;
        return THMAS_RX_OK;
    }
    struct thmas_gain_t s;
    (void)thmas_gain_unpack(&s, f->data, f->len);
    if (!finite(s.k_fb)) {
        return reject(b, THMAS_RX_NON_FINITE);
    }
    uint32_t probe[THMAS_MAX_HEARD];
    if (!thmas_gain_k_fb_is_in_range(s.k_fb) || s.n_followers < 1u || s.n_followers > 512u ||
        thmas_heard(s.topology, 1u, 0u, probe) == 0u) { /* (0: a topology it does not know) */
        return reject(b, THMAS_RX_OUT_OF_RANGE);
    }
    why = check_alive(b, &b->alive_gain, &b->cand_gain, s.alive);
    if (why != THMAS_RX_OK) {
        return reject(b, why);
    }
    b->counters.accepted++;
    b->k_fb = s.k_fb;
    b->have_k_fb = true;
    b->topology = s.topology;
    b->quantised = s.quantised != 0u;
    return THMAS_RX_OK;
}

/* another module's STATE */
static thmas_rx_t rx_state(thmas_board_t *b, const frame_of_t *fr, const thmas_frame_t *f)
{
    struct thmas_state_t s;
    (void)thmas_state_unpack(&s, f->data, f->len);
    if (!finite(s.x)) {
        return reject(b, THMAS_RX_NON_FINITE);
    }
    if (!thmas_state_x_is_in_range(s.x) || s.n_applied < -1 || s.n_applied > 1) {
        return reject(b, THMAS_RX_OUT_OF_RANGE);
    }
    if (b->last_sync_k < 0 || s.k != (uint16_t)b->last_sync_k) {
        return reject(b, THMAS_RX_STALE_STEP); /* (before the first SYNC: no step, all stale) */
    }
    thmas_rx_t why = check_alive(b, &b->alive_st[fr->module], &b->cand_st[fr->module], s.alive);
    if (why != THMAS_RX_OK) {
        return reject(b, why);
    }
    b->counters.accepted++;
    on_state(b, fr->module, &s);
    return THMAS_RX_OK;
}

/* the checks of one frame that need nothing of the protocol's state: format, ID, length, the
   E2E CRC; which frame it is in *fr */
static thmas_rx_t checked(const thmas_board_t *b, const thmas_frame_t *f, frame_of_t *fr)
{
    if (f->extended || f->remote || f->error) {
        return THMAS_RX_WRONG_FORMAT;
    }
    bool known = frame_of(b, f->id, fr);
    if (known && f->fd != (b->fd && thmas_network_format(fr->base))) {
        return THMAS_RX_WRONG_FORMAT; /* CAN FD where classic, or back */
    }
    if (f->len <= 8u && fr->module == b->module && fr->base != THMAS_SDO_REQUEST_FRAME_ID) {
        return THMAS_RX_OWN_ID; /* its STATE, EMCY, heartbeat or SDO answer */
    }
    if (!known) {
        return THMAS_RX_UNKNOWN_ID;
    }
    if (f->len != length_of(fr->base)) { /* (over 8 bytes: no frame of the protocol) */
        return THMAS_RX_WRONG_LENGTH;
    }
    if (thmas_protected(fr->base) &&
        f->data[f->len - 1u] != thmas_frame_crc(f->id, f->data, f->len, (uint8_t)(f->len - 1u))) {
        return THMAS_RX_BAD_CRC;
    }
    return THMAS_RX_OK;
}

bool thmas_board_sync_step(const thmas_board_t *b, const thmas_frame_t *f, uint16_t *k)
{
    frame_of_t fr;
    struct thmas_sync_t s;
    if (checked(b, f, &fr) != THMAS_RX_OK || fr.base != THMAS_SYNC_FRAME_ID) {
        return false;
    }
    (void)thmas_sync_unpack(&s, f->data, f->len);
    *k = s.k;
    return sync_in_range(&s);
}

thmas_rx_t thmas_board_rx(thmas_board_t *b, const thmas_frame_t *f, double now)
{
    frame_of_t fr;
    thmas_rx_t why = checked(b, f, &fr);
    if (why != THMAS_RX_OK) {
        return reject(b, why);
    }
    switch (fr.base) {
    case THMAS_NMT_FRAME_ID:
    case THMAS_SAFE_FRAME_ID:
    case THMAS_SYNC_FRAME_ID: return rx_command(b, &fr, f, now);
    case THMAS_REF_FRAME_ID:
    case THMAS_GAIN_FRAME_ID: return rx_parameters(b, &fr, f, now);
    case THMAS_STATE_FRAME_ID: return rx_state(b, &fr, f);
    case THMAS_SDO_REQUEST_FRAME_ID:
        b->counters.accepted++;
        if (fr.module == b->module) {
            struct thmas_sdo_request_t s;
            (void)thmas_sdo_request_unpack(&s, f->data, f->len);
            on_sdo(b, &s);
        }
        return THMAS_RX_OK;
    default: return rx_other(b, &fr, f);
    }
}
