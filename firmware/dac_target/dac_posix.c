/* POSIX port of the DAC target: UDP sockets and CLOCK_MONOTONIC around dac_core.
 *
 *   dac_target [options] --listen HOST:PORT --sync HOST:PORT [--amplitudes HOST:PORT]
 *   dac_target [options] --replay < script
 *
 * UDP: commands are received on --listen and stamped on arrival with the DAC clock
 * (CLOCK_MONOTONIC less the epoch: the start-up time, or --epoch S, a CLOCK_MONOTONIC time in
 * s, so that a process on the same host knows the DAC clock exactly); every cycle start sends
 * the sync message to --sync and, with --amplitudes, dac_encode_amplitudes' message (what the
 * cycle drives, for an actuator model such as the plant emulator's). Cycles that fall due
 * before a datagram's arrival are started first, so a command is on time exactly when it
 * arrived by its cycle's start; datagrams carry the kernel's receive time (SO_TIMESTAMPNS,
 * where the OS has it), so a port kept off the CPU still judges them by their arrival. Between
 * cycles the port sleeps in pselect (woken by a datagram) to --spin-us before the cycle start,
 * then polls the socket to it. --cycles N
 * stops after N cycles; --exit-with-parent stops when the process that started it is gone;
 * SIGINT / SIGTERM stop. At exit the counters, the state and the port's send counts are
 * printed as one JSON line.
 * Replay: a virtual clock driven by stdin lines "C T HEX" (datagram HEX arrives at DAC time
 * T s) and "T T" (time advances to T); each cycle start prints "S HEX A1 A2 A3 A4 CHANGED AHEX"
 * (the sync message, the amplitudes, the amplitude message), each datagram "R REASON" (ok or
 * the decode error).
 * Options: --period S (1/330), --v-limit V (2500), --watchdog-timeout S (0.05),
 * --watchdog-ramp S (0.02), --max-lead N (330), --spin-us US (50).
 * Authenticated link (docs/protocol.md): --key-file PATH (the key's bytes, surrounding
 * whitespace stripped as the Python side strips it) or --key-env NAME (an environment
 * variable holding the key in hex); the session is drawn from /dev/urandom at start, or
 * given as --session HEX (replay, tests).
 */
#define _POSIX_C_SOURCE 200809L
#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "dac_auth.h"
#include "dac_core.h"

#if defined(SO_TIMESTAMPNS) && !defined(SCM_TIMESTAMPNS)
#define SCM_TIMESTAMPNS SO_TIMESTAMPNS /* Linux: the control message has the option's number */
#endif

static dac_core dac;
static volatile sig_atomic_t stop;

static void on_signal(int sig) {
    (void)sig;
    stop = 1;
}

static double mono(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int parse_addr(const char *s, struct sockaddr_in *a) {
    char host[64];
    const char *colon = strrchr(s, ':');
    if (!colon || (size_t)(colon - s) >= sizeof host)
        return -1;
    memcpy(host, s, (size_t)(colon - s));
    host[colon - s] = 0;
    memset(a, 0, sizeof *a);
    a->sin_family = AF_INET;
    a->sin_port = htons((uint16_t)atoi(colon + 1));
    return inet_pton(AF_INET, host, &a->sin_addr) == 1 ? 0 : -1;
}

static void print_counters(FILE *f, const char *extra) {
    const dac_counters *c = &dac.counters;
    fprintf(f, "{\"commands\": %llu, \"applied\": %llu, \"late\": %llu, \"missed\": %llu, "
               "\"too_early\": %llu, \"superseded\": %llu, \"ignored_killed\": %llu, "
               "\"kills\": %llu, \"cycles\": %llu, \"watchdog\": %llu, \"bad\": {",
            (unsigned long long)c->commands, (unsigned long long)c->applied,
            (unsigned long long)c->late, (unsigned long long)c->missed,
            (unsigned long long)c->too_early, (unsigned long long)c->superseded,
            (unsigned long long)c->ignored_killed, (unsigned long long)c->kills,
            (unsigned long long)c->cycles, (unsigned long long)c->watchdog);
    int first = 1;
    for (int e = 1; e < DAC_ERR_COUNT; e++) {
        if (c->bad[e]) {
            fprintf(f, "%s\"%s\": %llu", first ? "" : ", ", dac_error_names[e],
                    (unsigned long long)c->bad[e]);
            first = 0;
        }
    }
    fprintf(f, "}%s}\n", extra ? extra : "");
    fflush(f);
}

static void print_hex(const uint8_t *b, size_t n) {
    for (size_t i = 0; i < n; i++)
        printf("%02x", b[i]);
}

static void replay_cycle(void) {
    int changed;
    uint8_t msg[DAC_MAX_MESSAGE + DAC_AUTH_OVERHEAD];
    int64_t k = dac_start_cycle(&dac, &changed);
    size_t n = dac_encode_sync(&dac, k, msg, sizeof msg);
    printf("S ");
    print_hex(msg, n);
    for (int i = 0; i < DAC_CHANNELS; i++)
        printf(" %.17g", dac.amplitudes[i]);
    printf(" %d ", changed);
    n = dac_encode_amplitudes(&dac, k, msg, sizeof msg);
    print_hex(msg, n);
    printf("\n");
}

static int replay(void) {
    char line[2 * DAC_MAX_MESSAGE + 128];
    while (fgets(line, sizeof line, stdin)) {
        char kind;
        double t;
        int used = 0;
        if (sscanf(line, " %c %lf %n", &kind, &t, &used) < 2)
            continue;
        while (dac_next_cycle_time(&dac) <= t)
            replay_cycle();
        if (kind == 'C') {
            uint8_t buf[DAC_MAX_MESSAGE + DAC_AUTH_OVERHEAD + 64];
            size_t n = 0;
            const char *h = line + used;
            unsigned v;
            while (n < sizeof buf && sscanf(h, "%2x", &v) == 1) {
                buf[n++] = (uint8_t)v;
                h += 2;
            }
            int changed;
            dac_error e = dac_on_datagram(&dac, buf, n, t, &changed);
            printf("R %s %d\n", dac_error_names[e], changed);
        }
    }
    print_counters(stdout, NULL);
    return 0;
}

typedef struct {
    unsigned long long syncs, amplitudes, send_errors;
} port_counts;

static port_counts sent;

static void send_cycle(int fd, const struct sockaddr_in *sync, const struct sockaddr_in *amps) {
    int changed;
    uint8_t msg[DAC_MAX_MESSAGE + DAC_AUTH_OVERHEAD];
    int64_t k = dac_start_cycle(&dac, &changed);
    size_t n = dac_encode_sync(&dac, k, msg, sizeof msg);
    if (sendto(fd, msg, n, 0, (const struct sockaddr *)sync, sizeof *sync) < 0)
        sent.send_errors++;
    else
        sent.syncs++;
    if (amps) {
        n = dac_encode_amplitudes(&dac, k, msg, sizeof msg);
        if (sendto(fd, msg, n, 0, (const struct sockaddr *)amps, sizeof *amps) < 0)
            sent.send_errors++;
        else
            sent.amplitudes++;
    }
}

typedef struct {
    const char *listen_at, *sync_to, *amps_to;
    long max_cycles;
    double epoch; /* CLOCK_MONOTONIC (s) of DAC time 0; < 0: the start-up time */
    double spin;  /* s before a cycle start spent polling instead of sleeping */
    int exit_with_parent;
} udp_options;

typedef struct {
    int fd;
    const struct sockaddr_in *sync, *amps;
    long max_cycles, done;
    double t0;                 /* CLOCK_MONOTONIC (s) of DAC time 0 */
    unsigned long long stamped; /* datagrams with a kernel receive time */
} udp_port;

static double realtime_less_mono(void) {
    struct timespec r;
    double m0 = mono();
    clock_gettime(CLOCK_REALTIME, &r);
    double m1 = mono();
    return (double)r.tv_sec + 1e-9 * (double)r.tv_nsec - 0.5 * (m0 + m1);
}

/* start every cycle due at DAC time t (s) */
static void start_due(udp_port *u, double t) {
    while (dac_next_cycle_time(&dac) <= t && (u->max_cycles < 0 || u->done < u->max_cycles)) {
        send_cycle(u->fd, u->sync, u->amps);
        u->done++;
    }
}

/* Hand every queued datagram to the core at its arrival time, after the cycles that started
 * before it: the kernel's receive time (SO_TIMESTAMPNS, CLOCK_REALTIME mapped to the DAC
 * clock) where there is one, else the time of the read. A port that was kept off the CPU
 * then judges each command as a DAC reading it on arrival would. */
static void drain(udp_port *u) {
    double off = realtime_less_mono();
    for (;;) {
        uint8_t buf[DAC_MAX_MESSAGE + DAC_AUTH_OVERHEAD + 1];
        union {
            char b[CMSG_SPACE(sizeof(struct timespec))];
            struct cmsghdr align;
        } ctl;
        struct iovec iov = {buf, sizeof buf};
        struct msghdr mh;
        memset(&mh, 0, sizeof mh);
        mh.msg_iov = &iov;
        mh.msg_iovlen = 1;
        mh.msg_control = ctl.b;
        mh.msg_controllen = sizeof ctl.b;
        ssize_t n = recvmsg(u->fd, &mh, MSG_DONTWAIT);
        if (n < 0)
            return;
        double t = mono() - u->t0;
#ifdef SCM_TIMESTAMPNS
        for (struct cmsghdr *c = CMSG_FIRSTHDR(&mh); c; c = CMSG_NXTHDR(&mh, c)) {
            if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS) {
                struct timespec ts;
                memcpy(&ts, CMSG_DATA(c), sizeof ts);
                double tk = (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec - off - u->t0;
                if (tk < t) /* never later than the read */
                    t = tk;
                u->stamped++;
            }
        }
#else
        (void)off;
#endif
        start_due(u, t);
        int changed;
        dac_on_datagram(&dac, buf, (size_t)n, t, &changed);
    }
}

static int run_udp(const udp_options *o) {
    struct sockaddr_in la, sa, aa;
    if (parse_addr(o->listen_at, &la) || parse_addr(o->sync_to, &sa) ||
        (o->amps_to && parse_addr(o->amps_to, &aa))) {
        fprintf(stderr, "dac_target: addresses are HOST:PORT (IPv4)\n");
        return 2;
    }
    int fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (fd < 0 || bind(fd, (struct sockaddr *)&la, sizeof la)) {
        perror("dac_target: bind");
        return 1;
    }
#ifdef SO_TIMESTAMPNS
    int on = 1;
    setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on); /* else: stamped on reading */
#endif
    udp_port u = {fd, &sa, o->amps_to ? &aa : NULL, o->max_cycles, 0,
                  o->epoch >= 0.0 ? o->epoch : mono(), 0};
    dac_config cfg = dac.cfg;
    uint8_t key[DAC_AUTH_MAX_KEY];
    size_t key_len = dac.key_len;
    uint64_t session = dac.session;
    memcpy(key, dac.key, key_len);
    if (dac_init(&dac, &cfg, mono() - u.t0) || /* the first cycle: the next one due */
        (key_len && dac_set_key(&dac, key, key_len, session))) {
        fprintf(stderr, "dac_target: configuration out of range\n");
        return 2;
    }
    memset(key, 0, sizeof key);
    pid_t parent = getppid();
    while (!stop && (u.max_cycles < 0 || u.done < u.max_cycles)) {
        double now = mono() - u.t0;
        drain(&u);
        if (now >= dac_next_cycle_time(&dac)) {
            if (o->exit_with_parent && getppid() != parent)
                break;
            start_due(&u, now);
            continue;
        }
        fd_set rd;
        FD_ZERO(&rd);
        FD_SET(fd, &rd);
        double wait = dac_next_cycle_time(&dac) - (mono() - u.t0) - o->spin;
        struct timespec ts = {0, 0};
        if (wait > 0.0) {
            ts.tv_sec = (time_t)wait;
            ts.tv_nsec = (long)((wait - (double)ts.tv_sec) * 1e9);
        }
        pselect(fd + 1, &rd, NULL, NULL, &ts, NULL); /* a datagram, the time, or a signal */
    }
    close(fd);
    char extra[320];
    snprintf(extra, sizeof extra,
             ", \"state\": \"%s\", \"port\": {\"syncs_sent\": %llu, \"amplitudes_sent\": %llu, "
             "\"send_errors\": %llu, \"kernel_stamped\": %llu, \"epoch\": %.9f}",
             dac_state_names[dac.state], sent.syncs, sent.amplitudes, sent.send_errors,
             u.stamped, u.t0);
    print_counters(stdout, extra);
    return 0;
}

static int is_space(uint8_t c) { return c == ' ' || (c >= '\t' && c <= '\r'); }

/* the key from --key-file (raw, whitespace stripped) or --key-env (hex); its length, or -1 */
static long load_key(const char *file, const char *env, uint8_t *key, size_t cap) {
    uint8_t raw[256];
    size_t n = 0;
    if (file) {
        FILE *f = fopen(file, "rb");
        if (!f)
            return -1;
        n = fread(raw, 1, sizeof raw, f);
        fclose(f);
    } else {
        const char *h = getenv(env);
        unsigned v;
        if (!h)
            return -1;
        while (n < sizeof raw && h[0] && h[1] && sscanf(h, "%2x", &v) == 1) {
            raw[n++] = (uint8_t)v;
            h += 2;
        }
        if (*h)
            return -1; /* not all hex */
    }
    size_t a = 0, b = n;
    while (a < b && is_space(raw[a]))
        a++;
    while (b > a && is_space(raw[b - 1]))
        b--;
    if (b - a > cap)
        return -1;
    memcpy(key, raw + a, b - a);
    return (long)(b - a);
}

static uint64_t random_session(void) {
    uint64_t s = 0;
    FILE *f = fopen("/dev/urandom", "rb");
    if (f) {
        if (fread(&s, sizeof s, 1, f) != 1)
            s = 0;
        fclose(f);
    }
    if (!s) /* no /dev/urandom: the clock, still distinct per start */
        s = (uint64_t)(mono() * 1e9) ^ ((uint64_t)getpid() << 32);
    return s;
}

int main(int argc, char **argv) {
    dac_config cfg = {1.0 / 330.0, 2500.0, 0.05, 0.02, 330};
    const char *key_file = NULL, *key_env = NULL, *session_hex = NULL;
    udp_options o = {NULL, NULL, NULL, -1, -1.0, 50e-6, 0};
    int replay_mode = 0;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(a, "--replay")) {
            replay_mode = 1;
            continue;
        }
        if (!strcmp(a, "--exit-with-parent")) {
            o.exit_with_parent = 1;
            continue;
        }
        if (!v) {
            fprintf(stderr, "dac_target: %s needs a value\n", a);
            return 2;
        }
        i++;
        if (!strcmp(a, "--listen"))
            o.listen_at = v;
        else if (!strcmp(a, "--sync"))
            o.sync_to = v;
        else if (!strcmp(a, "--amplitudes"))
            o.amps_to = v;
        else if (!strcmp(a, "--cycles"))
            o.max_cycles = atol(v);
        else if (!strcmp(a, "--epoch"))
            o.epoch = atof(v);
        else if (!strcmp(a, "--spin-us"))
            o.spin = 1e-6 * atof(v);
        else if (!strcmp(a, "--period"))
            cfg.period = atof(v);
        else if (!strcmp(a, "--v-limit"))
            cfg.v_limit = atof(v);
        else if (!strcmp(a, "--watchdog-timeout"))
            cfg.watchdog_timeout = atof(v);
        else if (!strcmp(a, "--watchdog-ramp"))
            cfg.watchdog_ramp = atof(v);
        else if (!strcmp(a, "--max-lead"))
            cfg.max_lead_cycles = atoi(v);
        else if (!strcmp(a, "--key-file"))
            key_file = v;
        else if (!strcmp(a, "--key-env"))
            key_env = v;
        else if (!strcmp(a, "--session"))
            session_hex = v;
        else {
            fprintf(stderr, "dac_target: unknown option %s\n", a);
            return 2;
        }
    }
    if (dac_init(&dac, &cfg, 0.0) || !(o.spin >= 0.0 && o.spin < 0.1)) {
        fprintf(stderr, "dac_target: configuration out of range\n");
        return 2;
    }
    if (key_file || key_env) {
        uint8_t key[DAC_AUTH_MAX_KEY];
        long n = load_key(key_file, key_env, key, sizeof key);
        uint64_t session = session_hex ? strtoull(session_hex, NULL, 16) : random_session();
        if (n < 0 || dac_set_key(&dac, key, (size_t)n, session)) {
            fprintf(stderr, "dac_target: the link key (--key-file / --key-env) cannot be read "
                            "or is not 16 to 64 bytes\n");
            return 2;
        }
        memset(key, 0, sizeof key);
    }
    if (replay_mode)
        return replay();
    if (!o.listen_at || !o.sync_to) {
        fprintf(stderr, "dac_target: give --listen HOST:PORT --sync HOST:PORT (or --replay)\n");
        return 2;
    }
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    return run_udp(&o);
}
