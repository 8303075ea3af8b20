/*
 * pair_floor: the machine's own floor for one real-time step on a rig's socket pair, as the
 * gateway's loop makes it with its boards in a process of their own: one frame sent, N frames
 * back from the other process, nothing else done (no checks, no law, no Python). Both sides
 * at SCHED_FIFO (the boards one below) where permitted, memory locked, paced by
 * clock_nanosleep every period, and waiting as a real-time rig does (SPIN_US: the pacer's
 * spin): the answers polled for, not slept for, for the spin after the frame went out, the
 * boards spinning for each frame from the spin before it is due (a period after the last) to
 * the spin after. What the gateway's send + collect could cost at best here. PERIOD_US 0 is
 * lockstep's: each step at once after the last, the boards spinning for the spin after they
 * answered; PRIORITY 0: no real time (lockstep's rig runs without).
 *
 *   pair_floor N STEPS PERIOD_US PRIORITY SPIN_US
 *
 * prints one line: "round trip p50 A us, p99 B us, max C us (N frames back, STEPS steps); O
 * overruns": an overrun is a step whose wake-up and round trip ended after the next step was due,
 * as the gateway's pacer counts them (the least a step of send + collect overruns here); at
 * PERIOD_US 0, "...; F frames/s" instead (frames out and back, all of the run's).
 */
#define _GNU_SOURCE
#include <poll.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#define FRAME 16 /* a classic struct can_frame */

static int by_value(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static void realtime(int priority)
{
    struct sched_param p = {.sched_priority = priority};
    (void)sched_setscheduler(0, SCHED_FIFO, &p); /* (refused: the figures say so by being worse) */
    (void)mlockall(MCL_CURRENT | MCL_FUTURE);
}

static double seconds(struct timespec t)
{
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return seconds(t);
}

/* poll for up to `s` seconds, to the microsecond */
static int poll_for(struct pollfd *p, double s)
{
    const long ns = (long)(s * 1e9);
    const struct timespec t = {.tv_sec = ns / 1000000000L, .tv_nsec = ns % 1000000000L};
    return ppoll(p, 1, &t, NULL);
}

int main(int argc, char **argv)
{
    if (argc != 6) {
        fprintf(stderr, "usage: pair_floor N STEPS PERIOD_US PRIORITY SPIN_US\n");
        return 2;
    }
    int n = atoi(argv[1]), steps = atoi(argv[2]), period_us = atoi(argv[3]);
    int priority = atoi(argv[4]), spin_us = atoi(argv[5]);
    if (n < 1 || n > 127 || steps < 1 || (period_us != 0 && period_us < 10) ||
        (priority != 0 && (priority < 2 || priority > 99)) || spin_us < 0 ||
        spin_us > 1000000 || (period_us != 0 && 2 * spin_us > period_us)) {
        fprintf(stderr, "pair_floor: N 1..127, STEPS >= 1, PERIOD_US 0 or >= 10, PRIORITY 0 "
                        "or 2..99, SPIN_US 0..PERIOD_US / 2 (0..1000000 at PERIOD_US 0)\n");
        return 2;
    }
    const double spin = spin_us * 1e-6;
    int sv[2];
    if (socketpair(AF_UNIX, SOCK_SEQPACKET, 0, sv) != 0) {
        perror("pair_floor: socketpair");
        return 1;
    }
    unsigned char frame[FRAME] = {0};
    pid_t boards = fork();
    if (boards == 0) { /* the boards: each frame in, N frames out, until the pair closes */
        close(sv[0]);
        if (priority != 0) {
            realtime(priority - 1);
        }
        for (double due = 0.0;;) {
            struct pollfd p = {sv[1], POLLIN, 0};
            if (due > 0.0 && spin > 0.0) { /* asleep until the spin before it, then spinning */
                const double from = due - spin - now_s();
                if (from <= 0.0 || poll_for(&p, from) == 0) {
                    while (poll(&p, 1, 0) == 0 && now_s() < due + spin) {
                    }
                }
            }
            if (recv(sv[1], frame, sizeof frame, 0) <= 0) {
                break;
            }
            due = now_s() + period_us * 1e-6;
            for (int i = 0; i < n; i++) {
                if (send(sv[1], frame, sizeof frame, 0) != (ssize_t)sizeof frame) {
                    return 1;
                }
            }
        }
        return 0;
    }
    close(sv[1]);
    if (priority != 0) {
        realtime(priority);
    }
    double *trip = calloc((size_t)steps, sizeof *trip);
    if (trip == NULL) {
        return 1;
    }
    struct timespec due;
    clock_gettime(CLOCK_MONOTONIC, &due);
    const double period = period_us * 1e-6, began = now_s();
    int overruns = 0;
    for (int k = 0; k < steps; k++) {
        due.tv_nsec += (long)period_us * 1000L;
        while (due.tv_nsec >= 1000000000L) {
            due.tv_nsec -= 1000000000L;
            due.tv_sec++;
        }
        if (period_us != 0) {
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &due, NULL);
        }
        double t0 = now_s();
        if (period_us != 0 && t0 - seconds(due) > period) {
            clock_gettime(CLOCK_MONOTONIC, &due); /* as the pacer: start afresh, not rush */
        }
        if (send(sv[0], frame, sizeof frame, 0) != (ssize_t)sizeof frame) {
            return 1;
        }
        for (int i = 0; i < n; i++) { /* polled for until the spin after t0, then asleep */
            ssize_t got;
            while ((got = recv(sv[0], frame, sizeof frame, MSG_DONTWAIT)) < 0 &&
                   now_s() < t0 + spin) {
            }
            if (got < 0) {
                got = recv(sv[0], frame, sizeof frame, 0);
            }
            if (got != (ssize_t)sizeof frame) {
                return 1;
            }
        }
        double t1 = now_s();
        trip[k] = (t1 - t0) * 1e6;
        if (t1 > seconds(due) + period) {
            overruns++;
        }
    }
    const double took = now_s() - began;
    close(sv[0]);
    waitpid(boards, NULL, 0);
    qsort(trip, (size_t)steps, sizeof *trip, by_value);
    printf("round trip p50 %.1f us, p99 %.1f us, max %.1f us (%d frames back, %d steps); ",
           trip[steps / 2], trip[(int)(0.99 * (steps - 1))], trip[steps - 1], n, steps);
    if (period_us == 0) {
        printf("%.0f frames/s\n", (double)steps * (n + 1) / took);
    } else {
        printf("%d overruns\n", overruns);
    }
    free(trip);
    return 0;
}
