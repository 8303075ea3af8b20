/*
 * thmas_leader: the leader of thmas_hil/algorithm/leader.py and the schedulers of
 * thmas_hil/algorithm/schedulers.py in C, the same arithmetic in the same order (equal bit for
 * bit: tests/test_cleader.py). The simulator's compiled kernel runs the schedulers alone (the
 * leader's context comes to it as arrays); the whole leader is there for a loop in C.
 *
 * A scheduler (eqs. 15-22 and the two practices) chooses sigma followers out of the available
 * ones each step; a new sigma or a new set of available followers starts it again. The leader
 * holds sigma(m), x_L and k_fb with the paper's timing (eqs. 3-6), clips sigma to the
 * followers available and says what the followers hear (float32 on a bus).
 *
 * No heap: a scheduler works in arrays of N its caller gives; the leader holds its own, for
 * up to THMAS_LEADER_MAX followers (a CANopen network's node-IDs).
 */
#ifndef THMAS_LEADER_H
#define THMAS_LEADER_H

#include <stdbool.h>
#include <stdint.h>

enum { THMAS_PAPER = 0, THMAS_ROTATING = 1, THMAS_SORTED = 2 };

typedef struct {
    int32_t kind;  /* THMAS_PAPER, THMAS_ROTATING or THMAS_SORTED */
    int32_t n_av;  /* followers available: av[0 .. n_av - 1], ascending */
    int32_t sigma; /* of the last set (0: the next set starts the schedule again) */
    int32_t start; /* rotating: the window's first position in av */
    /* the caller's arrays of N: av, the paper's combination (positions in av), and the
       sorted scheduler's order, scratch and distances */
    int32_t *av, *comb, *order, *scratch;
    double *err;
} thmas_sched_t;

/* A scheduler of `kind` over followers 0..n-1, all available, in the caller's arrays. */
void thmas_sched_init(thmas_sched_t *s, int32_t kind, int32_t n, int32_t *av, int32_t *comb,
                      int32_t *order, int32_t *scratch, double *err);
/* Schedule over av[0 .. n_av - 1] (ascending, n_av >= 1) from now on: the next set restarts. */
void thmas_sched_available(thmas_sched_t *s, const int32_t *av, int32_t n_av);
/* The active set of this step (1 <= sigma <= n_av) into set[0 .. sigma - 1], ascending;
   x: the followers' states as heard (the sorted scheduler's distance |x_i - xl|; NaN, never
   heard, counts as at xl). */
void thmas_sched_next(thmas_sched_t *s, int32_t sigma, const double *x, double xl, int32_t *set);

#define THMAS_LEADER_MAX 127

/* f(m)'s decision for a period (eq. 1); a value not `has` keeps the one in force. */
typedef struct {
    bool has_sigma, has_x_leader, has_k_fb;
    int32_t sigma;
    double x_leader, k_fb;
} thmas_decision_t;

typedef struct {
    int32_t m_steps, n, round; /* M, N, whether the followers hear float32 */
    /* the layer (LeaderLayer): sigma(m), x_L(k), k_fb, a reference that takes effect at
       the next step */
    int32_t sigma;
    double x_leader, k_fb, next_x_leader;
    bool pending;
    /* the followers available, as set (n_av = 0: nobody is scheduled) */
    int32_t n_av;
    int32_t av[THMAS_LEADER_MAX];
    thmas_sched_t sched;
    int32_t sched_av[THMAS_LEADER_MAX], comb[THMAS_LEADER_MAX], order[THMAS_LEADER_MAX],
        scratch[THMAS_LEADER_MAX];
    double err[THMAS_LEADER_MAX];
} thmas_leader_t;

/* One step of the leader (LeaderStep): the context in force, sigma as scheduled (clipped to
   the followers available), the active set (ascending, 0-based), x_L and k_fb as heard. */
typedef struct {
    int32_t ctx_sigma, sigma, n_active;
    double x_leader, k_fb, x_leader_heard, k_fb_heard;
    int32_t active[THMAS_LEADER_MAX];
} thmas_leader_step_t;

uint32_t thmas_leader_sizeof(void);
/* The leader of M steps a period over n followers (all available), scheduler `kind`, with
   period 0's sigma and x_L and the initial k_fb; false when n or the values are out of range. */
bool thmas_leader_init(thmas_leader_t *l, int32_t m_steps, int32_t n, int32_t kind, bool round,
                       int32_t sigma, double x_leader, double k_fb);
/* Schedule over these followers from now on (ascending); none: schedule nobody. A change
   starts the schedule again; false (nothing changed) when they are not ascending followers. */
bool thmas_leader_available(thmas_leader_t *l, const int32_t *av, int32_t n_av);
/* Enter step k (LeaderLayer.begin_step): the decision due at k = mM (NULL: none; taken at a
   boundary only) with the paper's timing; what step does first, and the context after the
   last step (x_L(K)). */
void thmas_leader_begin(thmas_leader_t *l, int64_t k, const thmas_decision_t *d);
/* Step k: the decision due at k = mM (NULL: none; taken at a boundary only), then the active
   set chosen from `heard` (the followers' states as heard, N of them). */
void thmas_leader_step(thmas_leader_t *l, int64_t k, const thmas_decision_t *d,
                       const double *heard, thmas_leader_step_t *out);

#endif
