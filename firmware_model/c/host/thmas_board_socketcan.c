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
 *
 * The plant is eq. (2): x(k+1) = x(k) + |w(k)| applied, as thmas_hil/algorithm/plant.py.
 * Boards on one socket hear each other as separate nodes would (their frames are handed to
 * the others here; the kernel does not echo them to the sending socket).
 */
#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include "thmas_board.h"
#include "thmas_plant.h"

#define MAX_QUEUE 4096u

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
    if (write(sock, &f, size) != (ssize_t)size) {
        tx_errors++;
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
                    "[--i-ac A --omega W --ts T --phase P --scale S] [--duration S]\n");
}

int main(int argc, char **argv)
{
    const char *iface = NULL;
    long inherited = -1;
    unsigned long n = 0, lo = 0, hi = 0, offset = 0;
    double watchdog = 0.5, heartbeat = 1.0, duration = -1.0;
    bool autostart = false, fd = false;
    static double x0[THMAS_MAX_MODULES];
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
    double t0 = now_s();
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
    for (uint16_t i = 0; i < n_boards; i++) {
        thmas_board_boot(&boards[i], now_s() - t0);
    }
    drain(now_s() - t0);
    fprintf(stderr, "thmas_board_socketcan: boards %lu-%lu of N = %lu on %s%s\n", lo, hi, n, iface,
            fd ? " (CAN FD)" : "");
    double next_tick = 0.0;
    while (!stopping && (duration < 0.0 || now_s() - t0 < duration)) {
        struct pollfd pfd = {sock, POLLIN, 0};
        int r = poll(&pfd, 1, 5);
        double now = now_s() - t0;
        if (r > 0) {
            struct canfd_frame raw;
            ssize_t got = read(sock, &raw, sizeof raw);
            if (got == 0 || (got < 0 && errno != EINTR && errno != EAGAIN)) {
                break; /* the other end of an inherited socket is gone */
            }
            if (got == (ssize_t)CAN_MTU || got == (ssize_t)CANFD_MTU) {
                thmas_frame_t f;
                memset(&f, 0, sizeof f);
                f.extended = (raw.can_id & CAN_EFF_FLAG) != 0u;
                f.remote = (raw.can_id & CAN_RTR_FLAG) != 0u;
                f.error = (raw.can_id & CAN_ERR_FLAG) != 0u;
                f.fd = got == (ssize_t)CANFD_MTU;
                f.id = raw.can_id & (f.extended ? CAN_EFF_MASK : CAN_SFF_MASK);
                f.len = raw.len > 8u ? 9u : raw.len;
                memcpy(f.data, raw.data, raw.len > 8u ? 8u : raw.len);
                deliver(&f, 0, now);
                drain(now);
            }
        }
        if (now >= next_tick) {
            next_tick = now + 0.005;
            for (uint16_t i = 0; i < n_boards; i++) {
                thmas_board_tick(&boards[i], now);
            }
            drain(now);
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
