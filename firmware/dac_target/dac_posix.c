/* POSIX port of the DAC target: UDP sockets and CLOCK_MONOTONIC around dac_core.
 *
 *   dac_target [options] --listen HOST:PORT --sync HOST:PORT [--amplitudes HOST:PORT]
 *   dac_target [options] --replay < script
 *
 * UDP: commands are received on --listen and stamped on arrival with the DAC clock (the
 * monotonic clock from start-up); every cycle start sends the sync message to --sync and,
 * with --amplitudes, ["A", 1, cycle, dac_time, [V1..V4]] (the latched amplitudes, for an
 * actuator model such as the plant emulator's). Cycles that fall due before a datagram's
 * arrival are started first, so a command is on time exactly when it arrived by its cycle's
 * start. --cycles N stops after N cycles; SIGINT / SIGTERM stop; the counters are printed as
 * one JSON line at exit.
 * Replay: a virtual clock driven by stdin lines "C T HEX" (datagram HEX arrives at DAC time
 * T s) and "T T" (time advances to T); each cycle start prints "S HEX A1 A2 A3 A4 CHANGED"
 * (the sync message, the amplitudes), each datagram "R REASON" (ok or the decode error).
 * Options: --period S (1/330), --v-limit V (2500), --watchdog-timeout S (0.05),
 * --watchdog-ramp S (0.02), --max-lead N (330).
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
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "dac_core.h"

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

static void print_counters(FILE *f) {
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
    fprintf(f, "}}\n");
    fflush(f);
}

static void print_hex(const uint8_t *b, size_t n) {
    for (size_t i = 0; i < n; i++)
        printf("%02x", b[i]);
}

static void replay_cycle(void) {
    int changed;
    uint8_t msg[DAC_MAX_MESSAGE];
    int64_t k = dac_start_cycle(&dac, &changed);
    size_t n = dac_encode_sync(&dac, k, msg, sizeof msg);
    printf("S ");
    print_hex(msg, n);
    for (int i = 0; i < DAC_CHANNELS; i++)
        printf(" %.17g", dac.amplitudes[i]);
    printf(" %d\n", changed);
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
            uint8_t buf[DAC_MAX_MESSAGE + 64];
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
    print_counters(stdout);
    return 0;
}

static void send_cycle(int fd, const struct sockaddr_in *sync, const struct sockaddr_in *amps) {
    int changed;
    uint8_t msg[DAC_MAX_MESSAGE];
    int64_t k = dac_start_cycle(&dac, &changed);
    size_t n = dac_encode_sync(&dac, k, msg, sizeof msg);
    sendto(fd, msg, n, 0, (const struct sockaddr *)sync, sizeof *sync);
    if (amps) {
        n = dac_encode_amplitudes(&dac, k, msg, sizeof msg);
        sendto(fd, msg, n, 0, (const struct sockaddr *)amps, sizeof *amps);
    }
}

static int run_udp(const char *listen_at, const char *sync_to, const char *amps_to,
                   long max_cycles) {
    struct sockaddr_in la, sa, aa;
    if (parse_addr(listen_at, &la) || parse_addr(sync_to, &sa) ||
        (amps_to && parse_addr(amps_to, &aa))) {
        fprintf(stderr, "dac_target: addresses are HOST:PORT (IPv4)\n");
        return 2;
    }
    int fd = socket(AF_INET, SOCK_DGRAM, 0);
    if (fd < 0 || bind(fd, (struct sockaddr *)&la, sizeof la)) {
        perror("dac_target: bind");
        return 1;
    }
    double t0 = mono();
    long done = 0;
    while (!stop && (max_cycles < 0 || done < max_cycles)) {
        double now = mono() - t0;
        double due = dac_next_cycle_time(&dac);
        if (now >= due) {
            send_cycle(fd, &sa, amps_to ? &aa : NULL);
            done++;
            continue;
        }
        struct pollfd p = {fd, POLLIN, 0};
        int wait_ms = (int)((due - now) * 1000.0); /* then spin the last millisecond */
        if (poll(&p, 1, wait_ms) > 0 && (p.revents & POLLIN)) {
            uint8_t buf[DAC_MAX_MESSAGE + 1];
            ssize_t n;
            while ((n = recv(fd, buf, sizeof buf, MSG_DONTWAIT)) >= 0) {
                double t = mono() - t0;
                while (dac_next_cycle_time(&dac) <= t && (max_cycles < 0 || done < max_cycles)) {
                    send_cycle(fd, &sa, amps_to ? &aa : NULL);
                    done++;
                }
                int changed;
                dac_on_datagram(&dac, buf, (size_t)n, t, &changed);
            }
        }
    }
    close(fd);
    print_counters(stdout);
    return 0;
}

int main(int argc, char **argv) {
    dac_config cfg = {1.0 / 330.0, 2500.0, 0.05, 0.02, 330};
    const char *listen_at = NULL, *sync_to = NULL, *amps_to = NULL;
    int replay_mode = 0;
    long max_cycles = -1;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(a, "--replay")) {
            replay_mode = 1;
            continue;
        }
        if (!v) {
            fprintf(stderr, "dac_target: %s needs a value\n", a);
            return 2;
        }
        i++;
        if (!strcmp(a, "--listen"))
            listen_at = v;
        else if (!strcmp(a, "--sync"))
            sync_to = v;
        else if (!strcmp(a, "--amplitudes"))
            amps_to = v;
        else if (!strcmp(a, "--cycles"))
            max_cycles = atol(v);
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
        else {
            fprintf(stderr, "dac_target: unknown option %s\n", a);
            return 2;
        }
    }
    if (dac_init(&dac, &cfg, 0.0)) {
        fprintf(stderr, "dac_target: configuration out of range\n");
        return 2;
    }
    if (replay_mode)
        return replay();
    if (!listen_at || !sync_to) {
        fprintf(stderr, "dac_target: give --listen HOST:PORT --sync HOST:PORT (or --replay)\n");
        return 2;
    }
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    return run_udp(listen_at, sync_to, amps_to, max_cycles);
}
