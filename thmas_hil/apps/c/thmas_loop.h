/*
 * thmas_loop: a real-time step of the gateway in C (thmas_hil/apps/gateway.py's Gateway.step
 * with the RealTime clock, in its order): the leader's step (thmas_leader), the wait for the
 * period (apps/pacing.py's Pacer), REF and GAIN when they change (apps/broadcast.py), SYNC,
 * the answers (apps/listen.py's collect with a DeadlineBudget, the common frames taken by
 * thmas_gateway_take) and who is alive (algorithm/liveness.py).
 *
 * thmas_loop_run runs a stretch of such steps in one call, past the period boundaries whose
 * decision (the higher layer's, checked by Python) another thread offered ahead (and up to
 * the first it did not), each handed off to a ring of
 * records (thmas_ring_t: the step's telemetry and times) that a Python thread turns into
 * telemetry while C goes on; the Python objects' state is mirrored in before the stretch and out
 * after it.
 *
 * The Python step stays the reference, and does whatever is not the common case, at the point
 * of the step where it arises: a frame the socket does not take at once is sent by
 * Python's sender, then thmas_loop_collect goes on; a frame the C take hands back is taken by
 * Python's listener (thmas_loop_answer if it answered), then thmas_loop_collect goes on; when
 * a module is lost or back, C updates the liveness and the leader's followers available and
 * logs the change for Python's roster to report. The liveness streaks and flags are the
 * roster's own arrays; the pacer's and the broadcaster's state is mirrored in and out around
 * C's steps (apps/cloop.py).
 *
 * POSIX (clock_gettime, clock_nanosleep); no heap.
 */
#ifndef THMAS_LOOP_H
#define THMAS_LOOP_H

#include <stdbool.h>
#include <stdint.h>

#include "thmas_gateway.h"
#include "thmas_leader.h"

typedef enum {
    THMAS_STEP_DONE = 0, /* the step is done (the liveness updated) */
    THMAS_STEP_SEND,     /* plan[sent] was not taken at once: Python sends plan[sent ..] */
    THMAS_STEP_BACK,     /* a frame for the Python path in io->back (io_end HAND_BACK), a
                            socket error (ERROR) or STATEs taken to account for (LIMIT) */
    THMAS_STEP_ALIVE,    /* the answers are in, and a module is lost or back while the
                            stretch's log of such changes is full */
    THMAS_STEP_PAUSE,    /* (thmas_loop_run) the stretch is over: the next step is Python's
                            to begin (a period boundary, or the steps asked for are done) */
} thmas_step_why_t;

typedef enum { THMAS_PLAN_REF = 1, THMAS_PLAN_GAIN, THMAS_PLAN_SYNC } thmas_plan_kind_t;

/* a frame of the step's plan, its values as the broadcaster's Reference / Gain / Sync */
typedef struct {
    int32_t kind;
    double v[5];
} thmas_plan_t;

/* One step done in C, as the gateway's telemetry has it (StepTelemetry; the active set and the
   answers as module ids - 1), with its times (s, perf_counter's clock; wall: time.time's). */
typedef struct {
    int64_t k;
    double late, t_leader, began, sent_at, heard, handed, wall;
    double x_leader_heard;
    int32_t sigma, ctx_sigma;
    uint32_t rx_frames, tx_frames, syncs, malformed, overruns; /* (overruns: the pacer's) */
    uint32_t stale; /* STATEs of another step taken (rejected) */
    uint8_t clipped, late_step; /* sigma clipped to the followers available; a module waited
                                   for until the deadline */
    uint16_t n_active;
    uint8_t active[THMAS_LISTEN_MODULES];
    uint64_t answered[2];
    uint64_t alive[2]; /* the modules alive after its answers (Gateway._alive) */
    double x[THMAS_LISTEN_MODULES];  /* x_i as last heard (i = module - 1) */
    int8_t n_prev[THMAS_LISTEN_MODULES];
    uint64_t stretch; /* the stretch it is of (loop->stretch; 64 bits: no padding) */
} thmas_record_t;

#define THMAS_RING_RECORDS 4096u

/* The hand-off, one writer (the loop) and one reader: records [tail, head) are the reader's;
   it gives them back with thmas_ring_release. A step that finds no room is counted (dropped)
   and not recorded; the loop never waits for the reader. */
typedef struct {
    uint32_t head, tail, dropped;
    thmas_record_t records[THMAS_RING_RECORDS];
} thmas_ring_t;

/* a step's schedule, as Roster.say_schedule is told it: sigma as scheduled (ctx_sigma),
   sigma clipped to the followers available, and whether it was */
typedef struct {
    int64_t k;
    int32_t ctx_sigma, sigma;
    bool clipped, nobody; /* (nobody: no follower was available to schedule) */
} thmas_said_t;

#define THMAS_SAID 64u

/* the modules lost and those back after a step's answers (Roster.report's events) */
typedef struct {
    int64_t k;
    uint64_t lost[2], back[2];
} thmas_changed_t;

#define THMAS_CHANGED 64u

typedef struct {
    /* configuration */
    thmas_gateway_t *io;
    thmas_leader_t *leader;
    int32_t n, m_steps;
    double period, spin;          /* the pacer's period and spin (s) */
    double guard;                 /* answers are waited for until this long before the next
                                     step is due (s: RealTime.guard) */
    double n_followers, topology; /* GAIN's fixed values */
    double quantised;
    int32_t lost_after, rejoin_after;
    double rejoin_grace;
    /* mirrored state: the pacer (Pacer: t0 on CLOCK_MONOTONIC, Python's perf_counter) */
    double t0;
    int64_t k;
    uint32_t overruns;
    /* ... the broadcaster (its last REF's x_L and sigma and last GAIN's k_fb, if any) */
    bool have_ref, have_gain;
    double ref_x, gain_k_fb;
    int32_t ref_sigma;
    int32_t ref_alive, gain_alive;
    /* ... and whether the receive guard has rejected a STATE of another step: a step that is
       no period boundary then takes them in C (Gateway.stale_unreported) */
    bool stale_counted;
    /* the decision for a stretch's first step when it is a period boundary (Python's) */
    thmas_decision_t decision;
    bool has_decision;
    /* the next boundary's decision, offered ahead by another thread (thmas_loop_offer): a
       stretch goes on past boundary ahead_k with it (-1: none offered), and comes back before
       the next step once `back` is set (thmas_loop_back) */
    thmas_decision_t ahead;
    bool ahead_has;
    int64_t ahead_k;
    int32_t back;
    uint32_t stretch; /* thmas_loop_run's calls */
    /* ... the liveness streaks (the roster's arrays, by module id 1..n) */
    uint8_t *alive;
    int32_t *misses, *streak;
    /* the step: the leader's, how late it began and its times (s: began, sent, heard), the
       frames planned and sent, SYNCs sent, frames taken in C (and datagrams that were none),
       and the answers (Listener.collect's
       state: who answered, who is waited for, the lost, the deadline, the grace, the overdue
       frames left) */
    thmas_leader_step_t st;
    double late, t_leader, began, sent_at, heard;
    thmas_plan_t plan[2 + (THMAS_LISTEN_MODULES + 39) / 40];
    uint16_t n_plan, sent;
    uint32_t syncs, rx_frames, malformed, stale;
    /* the modules whose STATE C took since Python last looked, in order (a take adds at most
       THMAS_LISTEN_MODULES: past that many, Python looks first) */
    uint16_t taken[2 * THMAS_LISTEN_MODULES];
    uint16_t n_taken;
    uint32_t n_heartbeats; /* heartbeats C took since Python last looked */
    uint32_t n_gaps;       /* alive counts their STATEs skipped (RxGuard.alive_gaps) */
    uint64_t answered[2], waiting[2], lost[2];
    double deadline;
    bool grace;
    int32_t overdue;
    thmas_listen_why_t io_end; /* why the last take returned */
    /* the stretch: its steps done in C, the modules whose STATEs they took and how many,
       the heartbeats they took, the alive counts skipped, their frames in and out, SYNCs,
       datagrams that were none, and late steps (a module waited for until the deadline, and
       begun later than a period: one each; STATEs of other steps: each record's stale) */
    uint32_t done, accepted, heartbeats, gaps, rx, tx, syncs_done, malformed_done, late_steps;
    uint64_t touched[2];
    /* ... and what Roster.say_schedule is told of them: the first one's schedule, then each
       where sigma's clipping or whether nobody was available changed (a stretch whose list
       is full ends before its next step) */
    thmas_said_t said[THMAS_SAID];
    uint32_t n_said;
    bool last_clipped, last_nobody;
    bool nobody; /* the step's leader had no follower available (Roster.say_schedule's) */
    /* ... and the modules lost or back after each of its steps' answers, in order (in C the
       leader schedules over those alive from the next step on, and the tracking of the alive
       counter starts again for each one back, as Gateway._alive does; a stretch with a
       change ends at the next period boundary, so that the roster says it within a period;
       a step whose change finds the list full comes back as ALIVE) */
    thmas_changed_t changed[THMAS_CHANGED];
    uint32_t n_changed;
    /* ... and the modules alive as a set (the liveness flags' at the stretch's start, then as
       each change leaves them): what each step's record says */
    uint64_t alive_bits[2];
} thmas_loop_t;

uint32_t thmas_loop_sizeof(void);
/* The current time on the pacer's clock (s: CLOCK_MONOTONIC, as Python's perf_counter). */
double thmas_loop_now(void);
/* Step loop->k, as far as C takes it (see above); at a boundary with loop->decision. */
thmas_step_why_t thmas_loop_step(thmas_loop_t *loop);
/* A stretch from loop->k on, at most `steps` steps (see above): each step done in C is
   handed off to `ring`, k on; PAUSE before a period boundary whose decision was not offered,
   once `steps` are done or when called back, else the step in progress comes back as
   thmas_loop_step's would. */
thmas_step_why_t thmas_loop_run(thmas_loop_t *loop, thmas_ring_t *ring, uint32_t steps);
/* The decision of boundary k (NULL: it decides nothing), from a thread other than the loop's,
   ahead of it: a stretch runs on past k with it. */
void thmas_loop_offer(thmas_loop_t *loop, int64_t k, const thmas_decision_t *decision);
/* From a thread other than the loop's: the stretch comes back before its next step. */
void thmas_loop_back(thmas_loop_t *loop);
/* The reader is done with the `n` records from the ring's tail on. */
void thmas_ring_release(thmas_ring_t *ring, uint32_t n);
/* The records handed off, for the reader (the records before it are whole). */
uint32_t thmas_ring_head(const thmas_ring_t *ring);
/* Go on with the answers (after Python sent the rest of the plan, or took a frame). */
thmas_step_why_t thmas_loop_collect(thmas_loop_t *loop);
/* Module `module` answered in Python (a frame handed back that it took as one). */
void thmas_loop_answer(thmas_loop_t *loop, uint16_t module);

#endif
