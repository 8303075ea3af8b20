/*
 * thmas_board_socketcan: module boards running the C firmware core on a Linux SocketCAN
 * interface (one raw AF_CAN socket), the plant emulated here. A board integrator's port
 * replaces this file: the seam is thmas_hw_t (send, read_state, apply_input, enter_safe).
 *
 *   thmas_board_socketcan --iface vcan0 --n 4 --ids 1-4 --x0 0,4,8,15 --w 200
 *       [--offset 0] [--watchdog 0.5] [--heartbeat 1] [--autostart] [--fd]
 *   thmas_board_socketcan --socket FD ...   (an inherited socket of SocketCAN's frame layout,
 *       e.g. one end of a rig's socket pair; the boards end when its other end is closed)
 *       [--i-ac A --omega W --ts T --phase P --scale S]   (MMC: w(k) = (w + A sin(W k T + P)) S)
 *       [--duration S]
 *       [--progress FD --gateway PID]   (in a rig: see below)
 *       [--sync-period P --sync-spin S]   (in a rig: see below)
 *
 * The plant is eq. (2): x(k+1) = x(k) + |w(k)| applied, as thmas_hil/algorithm/plant.py.
 * Boards on one socket hear each other as separate nodes would (their frames are handed to
 * the others here; the kernel does not echo them to the sending socket).
 *
 * In a rig whose gateway is ours (--progress: an inherited memory file of five doubles, the
 * gateway's thmas_hil.transport.evidence.RackProgress; --gateway: its process id) the boards
 * keep time as firmware_model/rack.py's ModuleRack does in a rig: they report their progress
 * there, and their time leaves out this program's own stalls and the silences of a gateway
 * that has not halted; a SYNC that a later one of the next step waiting in the same queue
 * supersedes is skipped.
 *
 * In a rig (--sync-period: the gateway's period, --sync-spin: its pacer's spin) the boards
 * expect each next SYNC a period after the last one came (in lockstep, period 0: as soon as
 * they answered it), and from the spin before it is due to the spin after, they wait for it
 * spinning, as the pacer waits for a step, not asleep: a process that sleeps until a frame
 * comes runs tens of microseconds after it here (a board's interrupt, a few), and the
 * gateway's step waits that long for every answer.
 */
#define _GNU_SOURCE /* ppoll */
#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <math.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include "thmas_board.h"
#include "thmas_plant.h"

#define MAX_QUEUE 4096u
#define TICK 0.005 /* s: how often the boards' timers run (rack.TICK) */
#define STALL 0.05 /* s: a wait this much longer than asked is a stall of our own (rack.STALL) */
/* RackProgress's doubles */
enum { DRAINED, OWES, SYNCED, SENT, SENT_AT, PROGRESS_VALUES };

typedef struct {
    double x;
    uint16_t module;
} plant_t;

static thmas_plant_t gain = {1.0, 0.0, 0.0, 0.0, 0.0, 1.0};

static int sock = -1;
static thmas_board_t boards[THMAS_MAX_MODULES];
static plant_t plants[THMAS_MAX_MODULES];
static uint16_t n_boards;
static thmas_frame_t queue[MAX_QUEUE]; /* frames the boards sent, for the other boards */
static uint16_t queue_from[MAX_QUEUE];
static unsigned q_head, q_tail;
static unsigned long tx_errors, queue_overflows;
static volatile sig_atomic_t stopping;
/* in a rig: the gateway's RackProgress (NULL: none), its process, the time left out of the
   boards' (ModuleRack.excused), when it was last accounted, and a wait asked for since */
static volatile double *progress;
static long gateway = -1;
static double excused, accounted, asked, max_age;
static double epoch; /* the boards' time 0 (monotonic s) */
/* in a rig: the SYNCs' period (0: lockstep's), the spin around each, when the next is due
   (0: none came yet) */
static double sync_period, sync_spin, sync_due;

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

/* -- the seam ----------------------------------------------------------------------------- */
static void hw_send(void *ctx, uint32_t id, const uint8_t *data, uint8_t len, bool fd)
{
    plant_t *p = ctx;
    struct canfd_frame f; /* a classic frame is its first CAN_MTU bytes */
    size_t size = fd ? CANFD_MTU : CAN_MTU;
    memset(&f, 0, sizeof f);
    f.can_id = id;
    f.len = len;
    f.flags = fd ? CANFD_BRS : 0u;
    memcpy(f.data, data, len);
    if (progress != NULL) { /* counted before it is sent: the gateway never hears it first */
        progress[SENT] += 1.0;
        progress[SENT_AT] = now_s();
    }
    if (write(sock, &f, size) != (ssize_t)size) {
        tx_errors++;
        if (progress != NULL) {
            progress[SENT] -= 1.0;
        }
        return;
    }
    if ((q_tail + 1u) % MAX_QUEUE == q_head) {
        queue_overflows++;
        return;
    }
    thmas_frame_t *q = &queue[q_tail];
    memset(q, 0, sizeof *q);
    q->id = id;
    q->fd = fd;
    q->len = len;
    memcpy(q->data, data, len);
    queue_from[q_tail] = p->module;
    q_tail = (q_tail + 1u) % MAX_QUEUE;
}

static double hw_read(void *ctx)
{
    return ((plant_t *)ctx)->x;
}

static void hw_apply(void *ctx, double applied, uint32_t step)
{
    plant_t *p = ctx;
    p->x = thmas_plant_step(&gain, p->x, applied, step);
}

static void hw_safe(void *ctx)
{
    (void)ctx; /* bypass: nothing is applied until the board runs again */
}

/* -- the bus -------------------------------------------------------------------------------- */
static void deliver(const thmas_frame_t *f, uint16_t from, double now)
{
    for (uint16_t i = 0; i < n_boards; i++) {
        if (boards[i].module != from) {
            (void)thmas_board_rx(&boards[i], f, now);
        }
    }
}

static void drain(double now)
{
    while (q_head != q_tail) {
        thmas_frame_t f = queue[q_head];
        uint16_t from = queue_from[q_head];
        q_head = (q_head + 1u) % MAX_QUEUE;
        deliver(&f, from, now);
    }
}

/* -- in a rig (ModuleRack's rig mode) ------------------------------------------------------- */
/* evidence.process_halted: the gateway stopped, ended or gone (its /proc state) */
static bool gateway_halted(void)
{
    char path[64], line[512];
    snprintf(path, sizeof path, "/proc/%ld/stat", gateway);
    FILE *f = fopen(path, "r");
    if (f == NULL) {
        return true;
    }
    size_t n = fread(line, 1, sizeof line - 1u, f);
    fclose(f);
    line[n] = '\0';
    char *close = strrchr(line, ')'); /* the command name, in parentheses, may hold anything */
    return close == NULL || close[1] == '\0' || strchr("TtZX", close[2]) != NULL;
}

/* ModuleRack._account: leave out of the boards' time this program's own stalls and, while the
   gateway has not halted, any time in which no running watchdog would have been fed for over
   half its time; returns the boards' time so accounted (the clock read once) */
static double account(void)
{
    double t = now_s();
    double gap = t - accounted, left_out = fmax(gap - asked - STALL, 0.0);
    accounted = t;
    asked = 0.0;
    double fed = INFINITY; /* the latest feed of a running watchdog */
    bool running = false;
    for (uint16_t i = 0; i < n_boards; i++) {
        double at;
        if (thmas_board_nmt(&boards[i]) == THMAS_OPERATIONAL) {
            at = thmas_board_fed(&boards[i], &at) ? at : -INFINITY;
            fed = running ? fmax(fed, at) : at;
            running = true;
        }
    }
    if (t - excused - epoch - fed > max_age / 2.0 && !gateway_halted()) {
        left_out = gap;
    }
    excused += left_out;
    return t - excused - epoch;
}

/* the boards' time now: in a rig as accounted, else the clock's (ModuleRack.now) */
static double boards_time(void)
{
    return progress != NULL ? account() : now_s() - epoch;
}

/* ModuleRack._current: the frames of a batch (`syncs` frames on the SYNC's ID among them) but
   the SYNCs of steps that a later SYNC of the next step supersedes (the gateway went on while
   the boards did not run) */
static void supersede(thmas_frame_t *batch, unsigned *n, unsigned syncs, uint16_t n_segments)
{
    static bool later[THMAS_K_MODULO];
    bool skip[4u * THMAS_MAX_MODULES + 64u];
    unsigned kept = 0;
    if (syncs <= n_segments) {
        return;
    }
    memset(later, 0, sizeof later);
    for (unsigned i = *n; i-- > 0;) {
        uint16_t k;
        skip[i] = false;
        if (thmas_board_sync_step(&boards[0], &batch[i], &k)) { /* (a stray one skips nothing) */
            skip[i] = later[(k + 1u) % THMAS_K_MODULO];
            later[k % THMAS_K_MODULO] = true;
        }
    }
    for (unsigned i = 0; i < *n; i++) {
        if (!skip[i]) {
            batch[kept++] = batch[i];
        }
    }
    *n = kept;
}

/* one frame from the socket, without waiting: 1 taken, 2 a datagram that is no frame
   (ignored), 0 none queued, -1 the other end of an inherited socket is gone */
static int take_frame(thmas_frame_t *f)
{
    struct canfd_frame raw;
    ssize_t got = recv(sock, &raw, sizeof raw, MSG_DONTWAIT | MSG_TRUNC); /* (its real length) */
    if (got < 0) {
        return errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR ? 0 : -1;
    }
    if (got == 0) {
        return -1;
    }
    if (got != (ssize_t)CAN_MTU && got != (ssize_t)CANFD_MTU) {
        return 2;
    }
    memset(f, 0, sizeof *f);
    f->extended = (raw.can_id & CAN_EFF_FLAG) != 0u;
    f->remote = (raw.can_id & CAN_RTR_FLAG) != 0u;
    f->error = (raw.can_id & CAN_ERR_FLAG) != 0u;
    f->fd = got == (ssize_t)CANFD_MTU;
    f->id = raw.can_id & (f->extended ? CAN_EFF_MASK : CAN_SFF_MASK);
    f->len = raw.len > 8u ? 9u : raw.len;
    memcpy(f->data, raw.data, raw.len > 8u ? 8u : raw.len);
    return 1;
}

/* whether a frame is there within `wait` s (asleep until one comes, to the microsecond) */
static bool sleep_for(struct pollfd *pfd, double wait)
{
    const long ns = (long)(wait * 1e9);
    const struct timespec t = {.tv_sec = ns / 1000000000L, .tv_nsec = ns % 1000000000L};
    return ppoll(pfd, 1, &t, NULL) > 0;
}

/* whether a frame is there by `until` (monotonic s), looked for without sleeping */
static bool spin_until(struct pollfd *pfd, double until)
{
    do {
        if (poll(pfd, 1, 0) > 0) {
            return true;
        }
    } while (now_s() < until);
    return false;
}

/* the wait for the next frame, from `now`: spinning while a SYNC is due (sync_due within the
   spin), else asleep up to TICK, and no longer than until the spin before the next SYNC */
static bool wait_frame(struct pollfd *pfd, double now)
{
    if (sync_due > 0.0 && now >= sync_due - sync_spin && now < sync_due + sync_spin) {
        return spin_until(pfd, sync_due + sync_spin);
    }
    double wait = TICK;
    if (sync_due > 0.0 && now < sync_due - sync_spin) {
        wait = fmin(wait, sync_due - sync_spin - now);
    }
    return sleep_for(pfd, wait);
}

static int parse_list(const char *text, double *out, int max)
{
    int n = 0;
    char *end;
    const char *s = text;
    while (*s && n < max) {
        out[n++] = strtod(s, &end);
        if (end == s) {
            return -1;
        }
        s = *end == ',' ? end + 1 : end;
    }
    return n;
}

static void on_signal(int sig)
{
    (void)sig;
    stopping = 1;
}

/* the raw CAN socket on `iface` (CAN FD frames too with fd); -1, said, when it cannot be */
static int open_iface(const char *iface, bool fd)
{
    sock = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (sock < 0) {
        fprintf(stderr, "thmas_board_socketcan: socket(PF_CAN): %s (no SocketCAN in this kernel?)\n",
                strerror(errno));
        return -1;
    }
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "%s", iface);
    if (ioctl(sock, SIOCGIFINDEX, &ifr) < 0) {
        fprintf(stderr, "thmas_board_socketcan: no interface %s: %s\n", iface, strerror(errno));
        return -1;
    }
    int on = 1; /* CAN FD frames in and out (classic ones still come as CAN_MTU) */
    if (fd && setsockopt(sock, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) < 0) {
        fprintf(stderr, "thmas_board_socketcan: CAN FD on %s: %s\n", iface, strerror(errno));
        return -1;
    }
    struct sockaddr_can addr;
    memset(&addr, 0, sizeof addr);
    addr.can_family = AF_CAN;
    addr.can_ifindex = ifr.ifr_ifindex;
    if (bind(sock, (struct sockaddr *)&addr, sizeof addr) < 0) {
        fprintf(stderr, "thmas_board_socketcan: bind %s: %s\n", iface, strerror(errno));
        return -1;
    }
    return 0;
}

static void usage(void)
{
    fprintf(stderr, "usage: thmas_board_socketcan --iface IF | --socket FD --n N --ids A-B "
                    "--x0 X1,X2,... "
                    "--w W [--offset O] [--watchdog S] [--heartbeat S] [--autostart] [--fd] "
                    "[--i-ac A --omega W --ts T --phase P --scale S] [--duration S] "
                    "[--progress FD --gateway PID] [--sync-period P --sync-spin S]\n");
}

int main(int argc, char **argv)
{
    const char *iface = NULL;
    long inherited = -1, progress_fd = -1;
    unsigned long n = 0, lo = 0, hi = 0, offset = 0;
    double watchdog = 0.5, heartbeat = 1.0, duration = -1.0;
    bool autostart = false, fd = false;
    static double x0[THMAS_MAX_MODULES];
    unsigned sync_given = 0u; /* (1: --sync-period, 2: --sync-spin) */
    int nx = -1;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(a, "--autostart")) {
            autostart = true;
            continue;
        }
        if (!strcmp(a, "--fd")) {
            fd = true;
            continue;
        }
        if (v == NULL) {
            usage();
            return 2;
        }
        i++;
        if (!strcmp(a, "--iface")) iface = v;
        else if (!strcmp(a, "--socket")) {
            char *end;
            inherited = strtol(v, &end, 10);
            if (*v == '\0' || *end != '\0' || inherited < 0 || inherited > 65535) {
                fprintf(stderr, "thmas_board_socketcan: --socket %s: not a descriptor\n", v);
                return 2;
            }
        }
        else if (!strcmp(a, "--progress") || !strcmp(a, "--gateway")) {
            char *end;
            long value = strtol(v, &end, 10);
            if (*v == '\0' || *end != '\0' || value < 0 || value > 4194304) {
                fprintf(stderr, "thmas_board_socketcan: %s %s: not a %s\n", a, v,
                        a[2] == 'p' ? "descriptor" : "process id");
                return 2;
            }
            *(a[2] == 'p' ? &progress_fd : &gateway) = value;
        }
        else if (!strcmp(a, "--n")) n = strtoul(v, NULL, 10);
        else if (!strcmp(a, "--ids")) {
            if (sscanf(v, "%lu-%lu", &lo, &hi) == 1) hi = lo;
        } else if (!strcmp(a, "--x0")) nx = parse_list(v, x0, THMAS_MAX_MODULES);
        else if (!strcmp(a, "--w")) gain.w = strtod(v, NULL);
        else if (!strcmp(a, "--offset")) offset = strtoul(v, NULL, 0);
        else if (!strcmp(a, "--watchdog")) watchdog = strtod(v, NULL);
        else if (!strcmp(a, "--heartbeat")) heartbeat = strtod(v, NULL);
        else if (!strcmp(a, "--i-ac")) gain.i_ac = strtod(v, NULL);
        else if (!strcmp(a, "--omega")) gain.omega = strtod(v, NULL);
        else if (!strcmp(a, "--ts")) gain.ts = strtod(v, NULL);
        else if (!strcmp(a, "--phase")) gain.phase = strtod(v, NULL);
        else if (!strcmp(a, "--scale")) gain.scale = strtod(v, NULL);
        else if (!strcmp(a, "--duration")) duration = strtod(v, NULL);
        else if (!strcmp(a, "--sync-period") || !strcmp(a, "--sync-spin")) {
            char *end;
            double value = strtod(v, &end);
            const bool period = a[7] == 'p'; /* (0: lockstep's, the next SYNC at once) */
            if (*v == '\0' || *end != '\0' || !(value >= 0.0 && value <= 1.0) ||
                (!period && value == 0.0)) {
                fprintf(stderr, "thmas_board_socketcan: %s %s: not a time in %s1] s\n", a, v,
                        period ? "[0, " : "(0, ");
                return 2;
            }
            *(period ? &sync_period : &sync_spin) = value;
            sync_given |= period ? 1u : 2u;
        }
        else {
            fprintf(stderr, "thmas_board_socketcan: unknown option %s\n", a);
            usage();
            return 2;
        }
    }
    if ((iface == NULL) == (inherited < 0) || n < 1 || n > THMAS_MAX_MODULES || lo < 1 || hi < lo || hi > n ||
        nx != (int)n || offset + n > THMAS_MAX_MODULES) {
        fprintf(stderr, "thmas_board_socketcan: need --iface or --socket, --n 1..127, --ids "
                        "within 1..N, "
                        "--x0 with N values, --offset with N + offset <= 127 (CANopen "
                        "node-IDs)\n");
        return 2;
    }
    if ((sync_given != 0u && sync_given != 3u) ||
        (sync_period > 0.0 && sync_spin > sync_period / 2.0)) {
        fprintf(stderr, "thmas_board_socketcan: --sync-period and --sync-spin go together, the "
                        "spin at most half a period other than 0\n");
        return 2;
    }
    if ((progress_fd < 0) != (gateway < 0)) {
        fprintf(stderr, "thmas_board_socketcan: --progress and --gateway go together (a rig)\n");
        return 2;
    }
    if (progress_fd >= 0) {
        struct stat st;
        void *mem = fstat((int)progress_fd, &st) == 0 && S_ISREG(st.st_mode) &&
                            st.st_size == (off_t)(PROGRESS_VALUES * sizeof(double))
                        ? mmap(NULL, PROGRESS_VALUES * sizeof(double), PROT_READ | PROT_WRITE,
                               MAP_SHARED, (int)progress_fd, 0)
                        : MAP_FAILED;
        if (mem == MAP_FAILED) {
            fprintf(stderr, "thmas_board_socketcan: --progress %ld: no memory file of %u "
                            "doubles\n", progress_fd, (unsigned)PROGRESS_VALUES);
            return 2;
        }
        progress = mem;
        progress[OWES] = INFINITY; /* (no faults here: no answer is ever held back) */
        close((int)progress_fd);
    }
    if (inherited >= 0) {
        struct stat st;
        int type = 0;
        socklen_t size = sizeof type;
        if (fstat((int)inherited, &st) != 0 || !S_ISSOCK(st.st_mode) ||
            getsockopt((int)inherited, SOL_SOCKET, SO_TYPE, &type, &size) != 0 ||
            (type != SOCK_SEQPACKET && type != SOCK_RAW)) {
            fprintf(stderr, "thmas_board_socketcan: --socket %ld: no open raw CAN socket or "
                            "socket pair end\n", inherited);
            return 2;
        }
        sock = (int)inherited;
        iface = "an inherited socket";
    } else if (open_iface(iface, fd) != 0) {
        return 1;
    }
    max_age = watchdog;
    epoch = accounted = now_s();
    n_boards = (uint16_t)(hi - lo + 1u);
    for (uint16_t i = 0; i < n_boards; i++) {
        uint16_t module = (uint16_t)(lo + i);
        plants[i] = (plant_t){x0[module - 1u], module};
        thmas_hw_t hw = {&plants[i], hw_send, hw_read, hw_apply, hw_safe};
        if (!thmas_board_init(&boards[i], module, (uint16_t)n, (uint16_t)offset, watchdog,
                              heartbeat, autostart, fd, hw)) {
            fprintf(stderr, "thmas_board_socketcan: --watchdog and --heartbeat: 0.001 .. 65.535 s\n");
            return 2;
        }
    }
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    setvbuf(stdout, NULL, _IOLBF, 0);
    double booted = boards_time();
    for (uint16_t i = 0; i < n_boards; i++) {
        thmas_board_boot(&boards[i], booted);
    }
    drain(booted);
    fprintf(stderr, "thmas_board_socketcan: boards %lu-%lu of N = %lu on %s%s\n", lo, hi, n, iface,
            fd ? " (CAN FD)" : "");
    double next_tick = 0.0;
    uint16_t n_segments = (uint16_t)((n + THMAS_MASK_BITS - 1u) / THMAS_MASK_BITS);
    unsigned most = 4u * (unsigned)n + 64u; /* frames taken in one poll at most (rack._drain) */
    static thmas_frame_t batch[4u * THMAS_MAX_MODULES + 64u];
    /* ModuleRack.poll: wait up to TICK for a frame, take what else is queued, handle the batch
       at the boards' time it came in, run the timers; in a rig, report the progress */
    while (!stopping && (duration < 0.0 || now_s() - epoch < duration)) {
        double began = now_s(), drained_at = began;
        bool drained = true, gone = false;
        unsigned got = 0;
        struct pollfd pfd = {sock, POLLIN, 0};
        asked = TICK; /* a wait this long is no stall of our own */
        double came = 0.0;
        if (wait_frame(&pfd, began)) {
            came = now_s();
            drained = false;
            for (unsigned taken = 0; taken < most; taken++) {
                double t = now_s();
                int r = take_frame(&batch[got]);
                if (r == 0) {
                    drained_at = t;
                    drained = true;
                    break;
                }
                if (r < 0) {
                    gone = true; /* the other end of an inherited socket is gone */
                    break;
                }
                got += r == 1;
            }
        }
        double at = boards_time();
        unsigned syncs = 0; /* (those superseded count as handled, as far as the gateway goes) */
        for (unsigned i = 0; i < got; i++) {
            syncs += batch[i].id == THMAS_SYNC_FRAME_ID + offset;
        }
        if (progress != NULL) {
            supersede(batch, &got, syncs, n_segments);
        }
        for (unsigned i = 0; i < got; i++) {
            deliver(&batch[i], 0, at);
            drain(at);
        }
        if (syncs > 0u && sync_spin > 0.0) { /* (in lockstep the next comes once answered) */
            sync_due = sync_period > 0.0 ? came + sync_period : now_s();
        }
        double now = now_s();
        if (now >= next_tick) {
            next_tick = now + TICK;
            double then = boards_time();
            for (uint16_t i = 0; i < n_boards; i++) {
                thmas_board_tick(&boards[i], then);
            }
        }
        drain(boards_time());
        if (progress != NULL) {
            progress[SYNCED] += (double)syncs;
            if (drained) {
                progress[DRAINED] = drained_at;
            }
        }
        if (gone) {
            break;
        }
    }
    static const char *reasons[THMAS_RX_REASONS] = {
        "ok", "wrong_format", "unknown_id", "wrong_length", "bad_crc", "out_of_range",
        "non_finite", "stale_step", "repeated_alive", "stale_alive"};
    unsigned long accepted = 0;
    fprintf(stderr, "thmas_board_socketcan: send errors %lu, queue overflows %lu; rejected:",
            tx_errors, queue_overflows);
    for (unsigned r = 1; r < THMAS_RX_REASONS; r++) {
        unsigned long count = 0;
        for (uint16_t i = 0; i < n_boards; i++) {
            count += boards[i].counters.rejected[r];
        }
        if (count) {
            fprintf(stderr, " %s %lu", reasons[r], count);
        }
    }
    for (uint16_t i = 0; i < n_boards; i++) {
        accepted += boards[i].counters.accepted;
    }
    fprintf(stderr, "; accepted %lu\n", accepted);
    for (uint16_t i = 0; i < n_boards; i++) {
        printf("module %u: x %.17g nmt %u watchdog trips %u\n", boards[i].module, plants[i].x,
               boards[i].nmt, boards[i].counters.watchdog_trips);
    }
    close(sock);
    return 0;
}
