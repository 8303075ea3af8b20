/*
 * The simulator's closed loop compiled: the steps of thmas_hil/simulation/simulator.py (the
 * readable reference) with the same arithmetic in the same order, so the two agree bit for bit.
 *
 * Per step k: the scheduler's active set (the paper's lexicographic walk over Phi(m), eqs.
 * 15-22; rotating windows; the sigma farthest from x_L), then for each active follower the
 * consensus input u_i = -k_fb sum_j a_ij (x_i - x_j) over what it hears (eq. 23), quantised to
 * sign(u_i) (eq. 30), and x_i(k+1) = x_i(k) + |w(k)| applied (eq. 2). The leader's context per
 * step (sigma(m), x_L, k_fb: eqs. 3-6) and |w(k)| come in as arrays.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

enum { PAPER = 0, ROTATING = 1, SORTED = 2 };
enum { RING = 0, BIDIRECTIONAL = 1, STAR = 2 };

typedef struct {
    int32_t n, m, k, scheduler, topology, quantised, round;
} kconf_t;

static double heard(double v, int32_t round)
{
    return round ? (double)(float)v : v;
}

/* the paper's next combination of 0..n-1 (combinations.advance); wraps to the first */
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

/* stable merge sort of idx by descending key (ties: lower index first, as argsort stable) */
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

static int cmp_int(const void *a, const void *b)
{
    int32_t x = *(const int32_t *)a, y = *(const int32_t *)b;
    return (x > y) - (x < y);
}

int thmas_simulate(const kconf_t *c, const int32_t *sigma_k, const double *xl_k,
                   const double *kfb_k, const double *gain_k, double *X, uint8_t *active,
                   double *U, int32_t *sigma_out)
{
    const int32_t n = c->n;
    const size_t row = (size_t)n + 1u;
    int32_t *set = calloc((size_t)n, sizeof *set);   /* the active set, sorted */
    int32_t *comb = calloc((size_t)n, sizeof *comb); /* the paper's combination */
    int32_t *idx = calloc((size_t)n, sizeof *idx), *tmp = calloc((size_t)n, sizeof *tmp);
    double *xh = calloc((size_t)n, sizeof *xh), *err = calloc((size_t)n, sizeof *err);
    if (!set || !comb || !idx || !tmp || !xh || !err) {
        free(set), free(comb), free(idx), free(tmp), free(xh), free(err);
        return -1;
    }
    int32_t last_sigma = 0, start = 0;
    for (int32_t k = 0; k < c->k; k++) {
        double *xk = X + (size_t)k * row, *nxt = xk + row;
        const int32_t s = sigma_k[k];
        const double xl = xl_k[k], xlh = heard(xl, c->round), kfb = heard(kfb_k[k], c->round);
        for (int32_t i = 0; i < n; i++) {
            xh[i] = heard(xk[i], c->round);
        }
        xk[n] = xl;
        /* the scheduler (restarts when sigma changes, as Scheduler.next) */
        if (c->scheduler == PAPER) {
            if (s != last_sigma) {
                for (int32_t j = 0; j < s; j++) {
                    comb[j] = j;
                }
            } else {
                advance(comb, s, n);
            }
            memcpy(set, comb, (size_t)s * sizeof *set);
        } else if (c->scheduler == ROTATING) {
            start = s != last_sigma ? 0 : (start + s) % n;
            for (int32_t j = 0; j < s; j++) {
                set[j] = (start + j) % n;
            }
            qsort(set, (size_t)s, sizeof *set, cmp_int);
        } else {
            for (int32_t i = 0; i < n; i++) {
                idx[i] = i;
                double e = xh[i] - xlh;
                err[i] = e < 0 ? -e : e;
            }
            sort_desc(idx, tmp, err, n);
            memcpy(set, idx, (size_t)s * sizeof *set);
            qsort(set, (size_t)s, sizeof *set, cmp_int);
        }
        last_sigma = s;
        sigma_out[k] = s;
        memcpy(nxt, xk, row * sizeof *nxt);
        /* eq. 23 over what each active follower hears, in the topology's order; eq. 30; eq. 2 */
        for (int32_t p = 0; p < s; p++) {
            const int32_t i = set[p];
            const double own = xk[i];
            double d;
            if (c->topology == STAR || s == 1) {
                d = xlh - own;
            } else if (c->topology == RING) {
                if (p == 0) {
                    d = xlh - own;
                    d += xh[set[s - 1]] - own;
                } else {
                    d = xh[set[p - 1]] - own;
                }
            } else if (s == 2) {
                if (p == 0) {
                    d = xlh - own;
                    d += xh[set[1]] - own;
                } else {
                    d = xh[set[0]] - own;
                }
            } else if (p == 0) {
                d = xlh - own;
                d += xh[set[1]] - own;
                d += xh[set[s - 1]] - own;
            } else {
                d = xh[set[p - 1]] - own;
                d += xh[set[(p + 1) % s]] - own;
            }
            double u = d * kfb;
            double applied = c->quantised ? (double)((u > 0.0) - (u < 0.0)) : u;
            nxt[i] = gain_k[k] * applied + own;
            if (U) {
                U[(size_t)k * (size_t)n + (size_t)i] = applied;
            }
            if (active) {
                active[(size_t)k * (size_t)n + (size_t)i] = 1;
            }
        }
    }
    free(set), free(comb), free(idx), free(tmp), free(xh), free(err);
    return 0;
}
