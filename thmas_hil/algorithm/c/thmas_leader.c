/*
 * thmas_leader: see thmas_leader.h. Each function names the Python it mirrors.
 */
#include "thmas_leader.h"

#include <string.h>

void thmas_sched_init(thmas_sched_t *s, int32_t kind, int32_t n, int32_t *av, int32_t *comb,
                      int32_t *order, int32_t *scratch, double *err)
{
    *s = (thmas_sched_t){.kind = kind, .av = av, .comb = comb, .order = order,
                         .scratch = scratch, .err = err};
    for (int32_t i = 0; i < n; i++) {
        av[i] = i;
    }
    s->n_av = n;
}

void thmas_sched_available(thmas_sched_t *s, const int32_t *av, int32_t n_av)
{
    memmove(s->av, av, (size_t)n_av * sizeof *av);
    s->n_av = n_av;
    s->sigma = 0; /* (Scheduler.set_available) */
}

/* the paper's next combination of positions 0..n-1 (combinations.advance); wraps to the
   first (eq. 22: i(k) = i(k-1) + 1, after the last set 0) */
static void advance(int32_t *c, int32_t sigma, int32_t n)
{
    int32_t i = sigma - 1;
    while (i >= 0 && c[i] == n - sigma + i) {
        i--;
    }
    if (i < 0) {
        for (int32_t j = 0; j < sigma; j++) {
            c[j] = j;
        }
        return;
    }
    c[i]++;
    for (int32_t j = i + 1; j < sigma; j++) {
        c[j] = c[j - 1] + 1;
    }
}

/* stable merge sort of idx by descending key (ties: lower position first, as numpy's stable
   argsort of -key) */
static void sort_desc(int32_t *idx, int32_t *tmp, const double *key, int32_t n)
{
    for (int32_t width = 1; width < n; width *= 2) {
        for (int32_t lo = 0; lo < n; lo += 2 * width) {
            int32_t mid = lo + width < n ? lo + width : n;
            int32_t hi = lo + 2 * width < n ? lo + 2 * width : n;
            int32_t a = lo, b = mid, o = lo;
            while (a < mid && b < hi) {
                tmp[o++] = key[idx[b]] > key[idx[a]] ? idx[b++] : idx[a++];
            }
            while (a < mid) {
                tmp[o++] = idx[a++];
            }
            while (b < hi) {
                tmp[o++] = idx[b++];
            }
        }
        memcpy(idx, tmp, (size_t)n * sizeof *idx);
    }
}

/* ascending insertion sort of sigma positions (the sorted scheduler's chosen few) */
static void sort_asc(int32_t *v, int32_t n)
{
    for (int32_t i = 1; i < n; i++) {
        const int32_t x = v[i];
        int32_t j = i - 1;
        for (; j >= 0 && v[j] > x; j--) {
            v[j + 1] = v[j];
        }
        v[j + 1] = x;
    }
}

void thmas_sched_next(thmas_sched_t *s, int32_t sigma, const double *x, double xl, int32_t *set)
{
    const int32_t n = s->n_av;
    const bool restart = sigma != s->sigma; /* (Scheduler.next) */
    s->sigma = sigma;
    if (s->kind == THMAS_PAPER) { /* PaperScheduler, eqs. 15-22 */
        if (restart) {
            for (int32_t j = 0; j < sigma; j++) {
                s->comb[j] = j;
            }
        } else {
            advance(s->comb, sigma, n);
        }
        for (int32_t j = 0; j < sigma; j++) {
            set[j] = s->av[s->comb[j]];
        }
    } else if (s->kind == THMAS_ROTATING) { /* RotatingScheduler: the window, ascending */
        s->start = restart ? 0 : (s->start + sigma) % n;
        const int32_t wrapped = s->start + sigma - n; /* positions 0 .. wrapped - 1 first */
        int32_t o = 0;
        for (int32_t p = 0; p < wrapped; p++) {
            set[o++] = s->av[p];
        }
        for (int32_t p = s->start; o < sigma; p++) {
            set[o++] = s->av[p];
        }
    } else { /* SortedScheduler: the sigma farthest from the leader, ties to the lower */
        for (int32_t p = 0; p < n; p++) {
            const double v = x[s->av[p]];
            const double e = (v == v ? v : xl) - xl; /* (NaN: never heard, at x_L) */
            s->order[p] = p;
            s->err[p] = e < 0 ? -e : e;
        }
        sort_desc(s->order, s->scratch, s->err, n);
        sort_asc(s->order, sigma);
        for (int32_t j = 0; j < sigma; j++) {
            set[j] = s->av[s->order[j]];
        }
    }
}

uint32_t thmas_leader_sizeof(void)
{
    return (uint32_t)sizeof(thmas_leader_t);
}

bool thmas_leader_init(thmas_leader_t *l, int32_t m_steps, int32_t n, int32_t kind, bool round,
                       int32_t sigma, double x_leader, double k_fb)
{
    if (m_steps < 1 || n < 1 || n > THMAS_LEADER_MAX || kind < THMAS_PAPER ||
        kind > THMAS_SORTED || sigma < 0) {
        return false;
    }
    memset(l, 0, sizeof *l);
    l->m_steps = m_steps, l->n = n, l->round = round;
    l->sigma = sigma, l->x_leader = x_leader, l->k_fb = k_fb;
    l->n_av = n;
    for (int32_t i = 0; i < n; i++) {
        l->av[i] = i;
    }
    thmas_sched_init(&l->sched, kind, n, l->sched_av, l->comb, l->order, l->scratch, l->err);
    return true;
}

bool thmas_leader_available(thmas_leader_t *l, const int32_t *av, int32_t n_av)
{
    if (n_av < 0 || n_av > l->n) {
        return false;
    }
    for (int32_t j = 0; j < n_av; j++) {
        if (av[j] < (j == 0 ? 0 : av[j - 1] + 1) || av[j] >= l->n) {
            return false; /* (not ascending, or not a follower) */
        }
    }
    /* (Leader.set_available: a change restarts the scheduler, unless nobody is left) */
    if (n_av == l->n_av && memcmp(av, l->av, (size_t)n_av * sizeof *av) == 0) {
        return true;
    }
    memmove(l->av, av, (size_t)n_av * sizeof *av);
    l->n_av = n_av;
    if (n_av > 0) {
        thmas_sched_available(&l->sched, av, n_av);
    }
    return true;
}

void thmas_leader_begin(thmas_leader_t *l, int64_t k, const thmas_decision_t *d)
{
    /* (LeaderLayer.begin_step, eqs. 3-6: sigma(m) and k_fb from k = mM itself; x_L from
       mM + 1, but at k = 0 at once) */
    if (l->pending) {
        l->x_leader = l->next_x_leader;
        l->pending = false;
    }
    if (d != NULL && k % l->m_steps == 0) {
        if (d->has_sigma) {
            l->sigma = d->sigma;
        }
        if (d->has_k_fb) {
            l->k_fb = d->k_fb;
        }
        if (d->has_x_leader) {
            if (k == 0) {
                l->x_leader = d->x_leader;
            } else {
                l->next_x_leader = d->x_leader;
                l->pending = true;
            }
        }
    }
}

/* what the followers hear: float32 on a bus */
static double heard(const thmas_leader_t *l, double v)
{
    return l->round ? (double)(float)v : v;
}

void thmas_leader_step(thmas_leader_t *l, int64_t k, const thmas_decision_t *d,
                       const double *x, thmas_leader_step_t *out)
{
    thmas_leader_begin(l, k, d);
    out->ctx_sigma = l->sigma;
    out->x_leader = l->x_leader;
    out->k_fb = l->k_fb;
    out->x_leader_heard = heard(l, l->x_leader);
    out->k_fb_heard = heard(l, l->k_fb);
    out->sigma = l->sigma < l->n_av ? l->sigma : l->n_av;
    out->n_active = out->sigma;
    if (out->sigma > 0) {
        thmas_sched_next(&l->sched, out->sigma, x, out->x_leader_heard, out->active);
    }
}
