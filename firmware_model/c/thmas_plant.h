/* The emulated plant of eq. (2), x(k+1) = x(k) + |w(k)| applied, as thmas_hil/algorithm/
   plant.py (Plant.abs_gain and Plant.step): the programs that emulate a module's hardware
   (host/thmas_board_socketcan.c, arm/script.c) use it; a real board measures its plant. MMC:
   w(k) = (w + i_ac sin(omega k ts + phase)) scale; i_ac = 0: w scale. */
#ifndef THMAS_PLANT_H
#define THMAS_PLANT_H

#include <math.h>
#include <stdint.h>

typedef struct {
    double w, i_ac, omega, ts, phase, scale;
} thmas_plant_t;

static inline double thmas_plant_step(const thmas_plant_t *p, double x, double applied,
                                      uint32_t step)
{
    double g;
    if (p->i_ac == 0.0) {
        g = fabs(p->w * p->scale);
    } else {
        g = fabs((p->w + p->i_ac * sin(p->omega * ((double)step * p->ts) + p->phase)) * p->scale);
    }
    return g * applied + x;
}

#endif
