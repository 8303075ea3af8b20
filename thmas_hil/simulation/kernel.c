/*
 * The simulator's closed loop compiled: the steps of thmas_hil/simulation/simulator.py (the
 * readable reference) with the same arithmetic in the same order, so the two agree bit for bit.
 *
 * Per step k: the scheduler's active set (the gateway's own C, thmas_hil/algorithm/c: the
 * paper's lexicographic walk over Phi(m), eqs. 15-22; rotating windows; the sigma farthest
 * from x_L), then for each active follower the
 * consensus input u_i = -k_fb sum_j a_ij (x_i - x_j) over what it hears (eq. 23), quantised to
 * sign(u_i) (eq. 30), and x_i(k+1) = x_i(k) + |w(k)| applied (eq. 2). The leader's context per
 * step (sigma(m), x_L, k_fb: eqs. 3-6) and |w(k)| come in as arrays.
 *
 * The run's metrics are taken on the fly (Trajectory.metrics in results/trajectory.py is their
 * numpy reference): the consensus error max_i |x_i - x_L| and its RMS at every k, the settling step,
 * the final window's maximum and RMS, each follower's time active, activations and switching
 * events; st = NULL measures nothing (a run kept whole is measured from its arrays). With
 * keep = 0 only two rows of X are held (the current and the next state), and U and the active
 * sets are not kept: memory O(N), not O(K N).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "thmas_leader.h"   /* the schedulers */
#include "thmas_topology.h" /* who hears whom: the board core's one function (firmware_model/c) */

typedef struct {
    int32_t n, m, k, scheduler, topology, quantised, round, keep, tail_start;
    double xl_final, tolerance, w, band;
} kconf_t;

/* what the run measured (per follower arrays of n; err / rms of k + 1 entries, or NULL) */
typedef struct {
    double *err, *rms;
    int64_t *active_count, *activations, *switches;
    double final_error, final_rms, tail_max, tail_sum_sq;
    int64_t last_outside;
} kstats_t;

/* the consensus error of one state row against x_L (eq. 26's distance) into the stats */
static void measure(kstats_t *st, const kconf_t *c, const double *x, double xl, int32_t k)
{
    double worst = 0.0, sum_sq = 0.0;
    for (int32_t i = 0; i < c->n; i++) {
        const double d = x[i] - xl, a = fabs(d);
        worst = a > worst ? a : worst;
        sum_sq += d * d;
    }
    const double rms = sqrt(sum_sq / c->n);
    if (st->err) {
        st->err[k] = worst, st->rms[k] = rms;
    }
    if (worst > c->tolerance) {
        st->last_outside = k;
    }
    if (k >= c->tail_start) {
        st->tail_max = worst > st->tail_max ? worst : st->tail_max;
        st->tail_sum_sq += sum_sq;
    }
    st->final_error = worst, st->final_rms = rms;
}

static double sign(double v)
{
    return (double)((v > 0.0) - (v < 0.0));
}

static double heard(double v, int32_t round)
{
    return round ? (double)(float)v : v;
}

int thmas_simulate(const kconf_t *c, const int32_t *sigma_k, const double *xl_k,
                   const double *kfb_k, const double *gain_k, double *X, uint8_t *active,
                   double *U, int32_t *sigma_out, kstats_t *st)
{
    const int32_t n = c->n;
    const size_t row = (size_t)n + 1u;
    int32_t *set = calloc((size_t)n, sizeof *set); /* the active set, sorted */
    int32_t *av = calloc((size_t)n, sizeof *av), *comb = calloc((size_t)n, sizeof *comb);
    int32_t *idx = calloc((size_t)n, sizeof *idx), *tmp = calloc((size_t)n, sizeof *tmp);
    double *xh = calloc((size_t)n, sizeof *xh), *err = calloc((size_t)n, sizeof *err);
    double *now = calloc((size_t)n, sizeof *now), *before = calloc((size_t)n, sizeof *before);
    double *turn = calloc((size_t)n, sizeof *turn); /* the last direction of a real move */
    uint8_t *on = calloc((size_t)n, 1u), *was_on = calloc((size_t)n, 1u);
    if (!set || !av || !comb || !idx || !tmp || !xh || !err || !now || !before || !turn ||
        !on || !was_on) {
        free(set), free(av), free(comb), free(idx), free(tmp), free(xh), free(err);
        free(now), free(before), free(turn), free(on), free(was_on);
        return -1;
    }
    thmas_sched_t sched;
    thmas_sched_init(&sched, c->scheduler, n, av, comb, idx, tmp, err);
    for (int32_t k = 0; k < c->k; k++) {
        double *xk = X + (size_t)(c->keep ? k : k & 1) * row;
        double *nxt = X + (size_t)(c->keep ? k + 1 : (k + 1) & 1) * row;
        const int32_t s = sigma_k[k];
        const double xl = xl_k[k], xlh = heard(xl, c->round), kfb = heard(kfb_k[k], c->round);
        for (int32_t i = 0; i < n; i++) {
            xh[i] = heard(xk[i], c->round);
        }
        xk[n] = xl;
        if (st) {
            measure(st, c, xk, xl, k);
        }
        /* the scheduler (restarts when sigma changes, as Scheduler.next) */
        if (s > 0) {
            thmas_sched_next(&sched, s, xh, xlh, set);
        }
        sigma_out[k] = s;
        memcpy(nxt, xk, row * sizeof *nxt);
        /* eq. 23 over what each active follower hears, in the topology's order; eq. 30; eq. 2 */
        for (int32_t p = 0; p < s; p++) {
            const int32_t i = set[p];
            const double own = xk[i];
            uint32_t h[THMAS_MAX_HEARD] = {THMAS_HEARD_LEADER, 0u, 0u};
            const uint32_t heard = thmas_heard((uint32_t)c->topology, (uint32_t)s, (uint32_t)p, h);
            double d = (h[0] == THMAS_HEARD_LEADER ? xlh : xh[set[h[0]]]) - own;
            for (uint32_t j = 1; j < heard; j++) {
                d += (h[j] == THMAS_HEARD_LEADER ? xlh : xh[set[h[j]]]) - own;
            }
            double u = d * kfb;
            double applied = c->quantised ? (double)((u > 0.0) - (u < 0.0)) : u;
            nxt[i] = gain_k[k] * applied + own;
            now[i] = applied;
            on[i] = 1;
            if (U) {
                U[(size_t)k * (size_t)n + (size_t)i] = applied;
            }
            if (active) {
                active[(size_t)k * (size_t)n + (size_t)i] = 1;
            }
        }
        /* time active, activations, switching events (Trajectory.duty/activations/switches) */
        for (int32_t i = 0; st && i < n; i++) {
            st->active_count[i] += on[i];
            st->activations[i] += on[i] && !was_on[i];
            if (c->quantised) {
                st->switches[i] += k > 0 && now[i] != before[i];
            } else if (fabs(now[i]) * c->w > c->band) {
                const double d = sign(now[i]);
                st->switches[i] += turn[i] != 0.0 && d != turn[i];
                turn[i] = d;
            }
            before[i] = now[i], was_on[i] = on[i];
            now[i] = 0.0, on[i] = 0;
        }
    }
    double *last = X + (size_t)(c->keep ? c->k : c->k & 1) * row;
    last[n] = c->xl_final;
    if (st) {
        measure(st, c, last, c->xl_final, c->k);
    }
    free(set), free(av), free(comb), free(idx), free(tmp), free(xh), free(err);
    free(now), free(before), free(turn), free(on), free(was_on);
    return 0;
}
