/*
 * thmas_loop: see thmas_loop.h. Each part names the Python it mirrors, in that Python's order.
 */
#define _GNU_SOURCE /* clock_nanosleep */
#include "thmas_loop.h"

#include <string.h>
#include <time.h>

#define MASK_BITS 40u   /* frames.MASK_BITS: modules per SYNC segment */
#define K_MODULO 4096   /* frames.K_MODULO */
#define M_MODULO 256    /* frames.M_MODULO */
#define ALIVE_MODULO 16 /* frames.ALIVE_MODULO */
#define BATCH 256u      /* listen.BATCH */
#define LIVENESS_CAP (1 << 30) /* liveness.CAP */

uint32_t thmas_loop_sizeof(void)
{
    return (uint32_t)sizeof(thmas_loop_t);
}

double thmas_loop_now(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static bool has(const uint64_t *set, int32_t i)
{
    return (set[i / 64] >> (i % 64)) & 1u;
}

static void put(uint64_t *set, int32_t i)
{
    set[i / 64] |= 1ull << (i % 64);
}

static bool none(const uint64_t *set)
{
    return set[0] == 0u && set[1] == 0u;
}

/* Pacer.wait: sleep, then spin, to t0 + k * period (the pace begins with step 0); an overrun
   when the last step's work did not fit; a step later than a period starts the pace afresh.
   How late it began (s). */
static double pace(thmas_loop_t *loop)
{
    double now = thmas_loop_now();
    if (loop->k == 0) {
        loop->t0 = now;
    }
    const double target = loop->t0 + (double)loop->k * loop->period;
    if (now > target) {
        loop->overruns++;
    }
    if (target - now > loop->spin) {
        const double until = target - loop->spin;
        struct timespec t = {.tv_sec = (time_t)until};
        t.tv_nsec = (long)((until - (double)t.tv_sec) * 1e9);
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL) != 0) {
        }
    }
    while ((now = thmas_loop_now()) < target) {
    }
    const double late = now - target;
    if (late > loop->period) {
        loop->t0 = now - (double)loop->k * loop->period;
    }
    return late;
}

/* Broadcaster.parameters and .sync: REF when x_L or sigma changed, GAIN when k_fb did (both
   every M steps), then the SYNC segments of the active set; the alive counters on as they go */
static void plan(thmas_loop_t *loop, double x_leader, int32_t sigma, double k_fb)
{
    const int64_t k = loop->k;
    const bool periodic = k % loop->m_steps == 0;
    loop->n_plan = 0;
    if (periodic || !loop->have_ref || loop->ref_x != x_leader || loop->ref_sigma != sigma) {
        loop->ref_alive = (loop->ref_alive + 1) % ALIVE_MODULO;
        loop->plan[loop->n_plan++] = (thmas_plan_t){
            THMAS_PLAN_REF,
            {x_leader, (double)((k / loop->m_steps) % M_MODULO), sigma, loop->ref_alive}};
        loop->have_ref = true, loop->ref_x = x_leader, loop->ref_sigma = sigma;
    }
    if (periodic || !loop->have_gain || loop->gain_k_fb != k_fb) {
        loop->gain_alive = (loop->gain_alive + 1) % ALIVE_MODULO;
        loop->plan[loop->n_plan++] = (thmas_plan_t){
            THMAS_PLAN_GAIN,
            {k_fb, loop->n_followers, loop->topology, loop->quantised, loop->gain_alive}};
        loop->have_gain = true, loop->gain_k_fb = k_fb;
    }
    const uint32_t segments = ((uint32_t)loop->n + MASK_BITS - 1u) / MASK_BITS;
    uint64_t masks[(THMAS_LISTEN_MODULES + MASK_BITS - 1u) / MASK_BITS] = {0};
    for (int32_t j = 0; j < loop->st.n_active; j++) {
        const uint32_t module = (uint32_t)loop->st.active[j]; /* (0-based: module - 1) */
        masks[module / MASK_BITS] |= 1ull << (module % MASK_BITS);
    }
    for (uint32_t s = 0; s < segments; s++) {
        loop->plan[loop->n_plan++] = (thmas_plan_t){
            THMAS_PLAN_SYNC, {(double)s, (double)(k % K_MODULO), (double)masks[s]}};
    }
}

/* the plan from loop->sent on, in C's senders; false at the first the socket did not take */
static bool send_plan(thmas_loop_t *loop)
{
    for (; loop->sent < loop->n_plan; loop->sent++) {
        const thmas_plan_t *p = &loop->plan[loop->sent];
        const double *v = p->v;
        thmas_sent_t r;
        if (p->kind == THMAS_PLAN_REF) {
            r = thmas_send_ref(loop->io, v[0], v[1], v[2], v[3]);
        } else if (p->kind == THMAS_PLAN_GAIN) {
            r = thmas_send_gain(loop->io, v[0], v[1], v[2], v[3], v[4]);
        } else {
            r = thmas_send_sync(loop->io, v[0], v[1], v[2]);
        }
        if (r != THMAS_SENT) {
            return false;
        }
        if (p->kind == THMAS_PLAN_SYNC) {
            loop->syncs++;
        }
    }
    return true;
}

static thmas_step_why_t alive(thmas_loop_t *loop);

/* Listener.collect with the real-time clock's DeadlineBudget (keepalive: none): takes in C
   until every live module answered (then a grace for the lost), or the deadline, polling
   without a wait for the pacer's spin after the frames went out; once the deadline passed,
   the frames already received are still taken (2N + 16 of them at most) */
static thmas_step_why_t answers(thmas_loop_t *loop)
{
    thmas_gateway_t *io = loop->io;
    const uint16_t k_wire = (uint16_t)(loop->k % K_MODULO);
    for (;;) {
        uint64_t left[2] = {loop->lost[0] & ~loop->answered[0],
                            loop->lost[1] & ~loop->answered[1]};
        if (none(loop->waiting)) {
            if (none(left)) {
                break;
            }
            if (!loop->grace) {
                const double until = thmas_loop_now() + loop->rejoin_grace;
                loop->deadline = until < loop->deadline ? until : loop->deadline;
                loop->grace = true;
            }
        }
        double wait = 0.0;
        if (thmas_loop_now() >= loop->deadline) {
            if (loop->overdue == 0) {
                break;
            }
            loop->overdue--;
        } else if (thmas_loop_now() >= loop->sent_at + loop->spin) { /* (else polled for) */
            const double w = loop->deadline - thmas_loop_now();
            wait = w > 0.0 ? w : 0.0;
        }
        if (loop->n_taken > THMAS_LISTEN_MODULES) { /* (a module answering again and again) */
            loop->io_end = THMAS_LISTEN_LIMIT;
            return THMAS_STEP_BACK;
        }
        const bool expired = thmas_loop_now() >= loop->deadline;
        uint64_t waiting[2] = {loop->waiting[0], loop->waiting[1]};
        uint64_t want[2] = {waiting[0] | left[0], waiting[1] | left[1]};
        io->stale_quiet = loop->stale_counted && loop->k % loop->m_steps != 0;
        const thmas_listen_why_t why = thmas_gateway_take(
            io, k_wire, waiting, want, wait, expired ? (uint32_t)loop->overdue + 1u : BATCH);
        loop->io_end = why;
        const uint32_t in_c = (uint32_t)io->n_answered + io->n_heartbeats + io->n_stale;
        loop->rx_frames += in_c;
        loop->n_heartbeats += io->n_heartbeats;
        loop->n_gaps += io->alive_gaps;
        loop->stale += io->n_stale;
        loop->malformed += io->malformed;
        for (uint16_t j = 0; j < io->n_answered; j++) {
            put(loop->answered, io->answered[j]);
            loop->taken[loop->n_taken++] = io->answered[j];
        }
        loop->waiting[0] = waiting[0], loop->waiting[1] = waiting[1];
        const uint32_t frames = in_c + (why == THMAS_GATEWAY_HAND_BACK ? 1u : 0u);
        if (expired) {
            loop->overdue -= frames > 1u ? (int32_t)(frames - 1u) : 0;
        }
        if (why == THMAS_GATEWAY_HAND_BACK || why == THMAS_LISTEN_ERROR) {
            return THMAS_STEP_BACK; /* (an error: python-can's own read says what it is) */
        }
        if (why == THMAS_LISTEN_CLOSED) {
            break; /* (the other end is gone: nothing more can come this step) */
        }
        if (why == THMAS_LISTEN_NOTHING && wait == 0.0 && expired) {
            break;
        }
    }
    loop->heard = thmas_loop_now();
    return alive(loop);
}

/* Gateway._alive: the step's answers into the liveness (Liveness.update), and when a module is
   lost or back, the followers the leader schedules from the next step on (Leader.
   set_available) and the alive tracking of those back started again (RxGuard.forget), the
   change logged for the roster's events; ALIVE (nothing changed) when the log is full */
static thmas_step_why_t alive(thmas_loop_t *loop)
{
    uint64_t lost[2] = {0}, back[2] = {0};
    for (int32_t i = 1; i <= loop->n; i++) {
        const bool answered = has(loop->answered, i);
        if (answered ? !loop->alive[i] && loop->streak[i] + 1 >= loop->rejoin_after
                     : loop->alive[i] && loop->misses[i] + 1 >= loop->lost_after) {
            put(loop->alive[i] ? lost : back, i);
        }
    }
    const bool changed = !none(lost) || !none(back);
    if (changed && loop->n_changed == THMAS_CHANGED) {
        return THMAS_STEP_ALIVE;
    }
    int32_t av[THMAS_LISTEN_MODULES];
    int32_t n_av = 0;
    for (int32_t i = 1; i <= loop->n; i++) {
        if (has(loop->answered, i)) {
            loop->misses[i] = 0;
            loop->streak[i] += loop->streak[i] < LIVENESS_CAP;
        } else {
            loop->streak[i] = 0;
            loop->misses[i] += loop->misses[i] < LIVENESS_CAP;
        }
        loop->alive[i] = (uint8_t)(has(back, i) || (loop->alive[i] && !has(lost, i)));
        if (changed && loop->alive[i]) { /* (the leader's followers: only when they change) */
            av[n_av++] = i - 1;
        }
        if (has(back, i)) {
            loop->io->last[i] = THMAS_LISTEN_NONE, loop->io->candidate[i] = THMAS_LISTEN_NONE;
        }
    }
    if (changed) {
        (void)thmas_leader_available(loop->leader, av, n_av); /* (ascending, all followers) */
        for (unsigned w = 0; w < 2u; w++) {
            loop->alive_bits[w] = (loop->alive_bits[w] & ~lost[w]) | back[w];
        }
        thmas_changed_t *c = &loop->changed[loop->n_changed++];
        c->k = loop->k;
        memcpy(c->lost, lost, sizeof lost), memcpy(c->back, back, sizeof back);
    }
    return THMAS_STEP_DONE;
}

thmas_step_why_t thmas_loop_step(thmas_loop_t *loop)
{
    /* Gateway._step: the leader's step, the period, the frames out, the answers */
    const double t0 = thmas_loop_now();
    loop->nobody = loop->leader->n_av == 0;
    const bool boundary = loop->k % loop->m_steps == 0 && loop->has_decision;
    thmas_leader_step(loop->leader, loop->k, boundary ? &loop->decision : NULL, loop->io->x,
                      &loop->st);
    loop->t_leader = thmas_loop_now() - t0;
    loop->late = pace(loop);
    loop->began = thmas_loop_now();
    /* (RealTime.budget: until the guard before the next step is due) */
    const double due = loop->t0 + (double)(loop->k + 1) * loop->period - loop->guard;
    loop->deadline = due > loop->began ? due : loop->began;
    const int32_t sigma = loop->st.sigma ? loop->st.sigma : loop->st.ctx_sigma;
    plan(loop, loop->st.x_leader, sigma, loop->st.k_fb);
    loop->sent = 0, loop->syncs = 0, loop->rx_frames = 0, loop->malformed = 0, loop->n_taken = 0;
    loop->stale = 0, loop->n_heartbeats = 0, loop->n_gaps = 0;
    memset(loop->answered, 0, sizeof loop->answered);
    memset(loop->waiting, 0, sizeof loop->waiting);
    memset(loop->lost, 0, sizeof loop->lost);
    for (int32_t i = 1; i <= loop->n; i++) {
        put(loop->alive[i] ? loop->waiting : loop->lost, i);
    }
    loop->grace = false;
    loop->overdue = 2 * loop->n + 16;
    if (!send_plan(loop)) {
        return THMAS_STEP_SEND;
    }
    loop->sent_at = thmas_loop_now();
    return answers(loop);
}

thmas_step_why_t thmas_loop_collect(thmas_loop_t *loop)
{
    loop->n_taken = 0, loop->n_heartbeats = 0, loop->n_gaps = 0; /* (Python accounted for them) */
    if (loop->sent < loop->n_plan) {
        loop->sent = loop->n_plan; /* (Python sent the rest) */
        loop->sent_at = thmas_loop_now();
    }
    return answers(loop);
}

/* the step just done, into the ring (Gateway._telemetry's values, the step's times) */
static void hand_off(thmas_loop_t *loop, thmas_ring_t *ring)
{
    for (uint16_t j = 0; j < loop->n_taken; j++) {
        put(loop->touched, loop->taken[j]);
    }
    loop->accepted += loop->n_taken, loop->heartbeats += loop->n_heartbeats;
    loop->gaps += loop->n_gaps;
    loop->rx += loop->rx_frames, loop->tx += loop->n_plan, loop->syncs_done += loop->syncs;
    loop->malformed_done += loop->malformed;
    const bool late_step = !none(loop->waiting);
    loop->late_steps += (uint32_t)late_step + (uint32_t)(loop->late > loop->period);
    const bool clipped = loop->st.sigma < loop->st.ctx_sigma;
    const bool changed = clipped != loop->last_clipped || loop->nobody != loop->last_nobody;
    if ((loop->done == 0 || changed) && loop->n_said < THMAS_SAID) {
        loop->said[loop->n_said++] =
            (thmas_said_t){loop->k, loop->st.ctx_sigma, loop->st.sigma, clipped, loop->nobody};
    }
    loop->last_clipped = clipped, loop->last_nobody = loop->nobody;
    const uint32_t tail = __atomic_load_n(&ring->tail, __ATOMIC_ACQUIRE);
    if (ring->head - tail >= THMAS_RING_RECORDS) {
        ring->dropped++;
        return;
    }
    thmas_record_t *r = &ring->records[ring->head % THMAS_RING_RECORDS];
    const thmas_leader_step_t *st = &loop->st;
    r->k = loop->k;
    r->late = loop->late, r->t_leader = loop->t_leader, r->began = loop->began;
    r->sent_at = loop->sent_at, r->heard = loop->heard;
    r->x_leader_heard = st->x_leader_heard;
    r->sigma = st->sigma, r->ctx_sigma = st->ctx_sigma;
    r->rx_frames = loop->rx_frames, r->tx_frames = loop->n_plan, r->syncs = loop->syncs;
    r->malformed = loop->malformed, r->overruns = loop->overruns, r->stale = loop->stale;
    r->clipped = clipped, r->late_step = late_step;
    r->n_active = (uint16_t)st->n_active;
    for (int32_t j = 0; j < st->n_active; j++) {
        r->active[j] = (uint8_t)st->active[j];
    }
    r->answered[0] = loop->answered[0], r->answered[1] = loop->answered[1];
    memcpy(r->alive, loop->alive_bits, sizeof r->alive);
    memcpy(r->x, loop->io->x, (size_t)loop->n * sizeof r->x[0]);
    memcpy(r->n_prev, loop->io->n_prev, (size_t)loop->n * sizeof r->n_prev[0]);
    struct timespec wall;
    clock_gettime(CLOCK_REALTIME, &wall);
    r->wall = (double)wall.tv_sec + (double)wall.tv_nsec * 1e-9;
    r->stretch = loop->stretch;
    r->handed = thmas_loop_now();
    __atomic_store_n(&ring->head, ring->head + 1u, __ATOMIC_RELEASE);
}

thmas_step_why_t thmas_loop_run(thmas_loop_t *loop, thmas_ring_t *ring, uint32_t steps)
{
    loop->done = 0, loop->accepted = 0, loop->heartbeats = 0, loop->gaps = 0;
    loop->rx = 0, loop->tx = 0, loop->syncs_done = 0;
    loop->malformed_done = 0, loop->late_steps = 0;
    loop->n_said = 0, loop->n_changed = 0;
    loop->stretch++;
    memset(loop->touched, 0, sizeof loop->touched);
    memset(loop->alive_bits, 0, sizeof loop->alive_bits); /* (Python's steps may have changed
                                                             the flags since the last stretch) */
    for (int32_t i = 1; i <= loop->n; i++) {
        if (loop->alive[i]) {
            put(loop->alive_bits, i);
        }
    }
    for (uint32_t s = 0; s < steps; s++) {
        if (s > 0 && __atomic_exchange_n(&loop->back, 0, __ATOMIC_ACQ_REL)) {
            break;
        }
        if (s > 0 && loop->n_said == THMAS_SAID) {
            break; /* (what Roster.say_schedule is told: the list is full) */
        }
        if (s > 0 && loop->k % loop->m_steps == 0) {
            if (__atomic_load_n(&loop->ahead_k, __ATOMIC_ACQUIRE) != loop->k ||
                loop->n_changed > 0u) {
                break; /* (not decided yet, or with actions for Python to send; or modules
                          lost or back to say: at the latest a period after their step) */
            }
            loop->decision = loop->ahead, loop->has_decision = loop->ahead_has;
        }
        const thmas_step_why_t why = thmas_loop_step(loop);
        if (why != THMAS_STEP_DONE) {
            return why;
        }
        hand_off(loop, ring);
        loop->done++;
        loop->k++;
        if (loop->io_end == THMAS_LISTEN_CLOSED) {
            break; /* (the other end is gone: the Python path knows what that is) */
        }
    }
    return THMAS_STEP_PAUSE;
}

void thmas_loop_offer(thmas_loop_t *loop, int64_t k, const thmas_decision_t *decision)
{
    loop->ahead_has = decision != NULL;
    if (decision != NULL) {
        loop->ahead = *decision;
    }
    __atomic_store_n(&loop->ahead_k, k, __ATOMIC_RELEASE);
}

void thmas_loop_back(thmas_loop_t *loop)
{
    __atomic_store_n(&loop->back, 1, __ATOMIC_RELEASE);
}

uint32_t thmas_ring_head(const thmas_ring_t *ring)
{
    return __atomic_load_n(&ring->head, __ATOMIC_ACQUIRE);
}

void thmas_ring_release(thmas_ring_t *ring, uint32_t n)
{
    __atomic_store_n(&ring->tail, ring->tail + n, __ATOMIC_RELEASE);
}

void thmas_loop_answer(thmas_loop_t *loop, uint16_t module)
{
    put(loop->answered, module);
    loop->waiting[module / 64u] &= ~(1ull << (module % 64u));
}
