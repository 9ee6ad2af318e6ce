/* DAC target core: the protocol of docs/protocol.md with no OS dependency.
 *
 * Commands (msgpack ["C", 1, seq, cycle, [V1..V4], flags, sent_at]) are decoded and
 * validated as protocol.decode_dac_command validates them; a rejected datagram is counted
 * under its reason. Cycle k starts at DAC time k * period, at the start of the rising phase
 * of the drive waveform; the newest command for cycle k that arrived no later than that
 * start is latched then (applied), a command for a cycle already started is late, a cycle
 * that starts with no new command while active is missed (the last amplitudes are held).
 * States as plant_emulator.actuation.dac.DacModel: idle, active, tripped (no accepted
 * command, neither late nor too early, for watchdog_timeout: the amplitudes fall linearly to
 * zero over watchdog_ramp, one step per cycle start; the next accepted command recovers)
 * and killed (FLAG_KILL zeroes the amplitudes at
 * once; commands are ignored until one comes with neither FLAG_ENABLE nor FLAG_KILL).
 * Every cycle start yields a sync message ["S", 1, cycle, dac_time, applied, late, missed,
 * watchdog, seq]. Times are DAC times (s) from the port's clock.
 */
#ifndef DAC_CORE_H
#define DAC_CORE_H

#include <stddef.h>
#include <stdint.h>

#define DAC_CHANNELS 4
#define DAC_MAX_MESSAGE 256
#define DAC_MAX_LEAD 1024 /* largest max_lead_cycles (the pending ring's size) */
#define DAC_FLAG_ENABLE 1u
#define DAC_FLAG_KILL 2u
#define DAC_FLAG_LAND 4u
#define DAC_MAX_AMPLITUDE 2500.0

typedef enum { DAC_IDLE, DAC_ACTIVE, DAC_TRIPPED, DAC_KILLED } dac_state;

typedef enum {
    DAC_OK = 0,
    DAC_ERR_OVERSIZED,
    DAC_ERR_SHORT,
    DAC_ERR_MALFORMED,
    DAC_ERR_WRONG_TYPE,
    DAC_ERR_WRONG_VERSION,
    DAC_ERR_BAD_FIELD,
    DAC_ERR_OUT_OF_RANGE,
    DAC_ERR_NON_FINITE,
    DAC_ERR_UNAUTHENTICATED, /* an authenticated link: no valid tag */
    DAC_ERR_OTHER_SESSION,   /* a command sealed for another DAC session */
    DAC_ERR_REPLAYED,        /* a command whose sent_at is not after the last accepted */
    DAC_ERR_COUNT
} dac_error;

extern const char *const dac_error_names[DAC_ERR_COUNT]; /* protocol.DecodeError reasons */
extern const char *const dac_state_names[4];              /* DacModel.state: idle, active, ... */

typedef struct {
    uint32_t seq;
    int64_t cycle;
    double amplitudes[DAC_CHANNELS];
    uint32_t flags;
    double sent_at;
} dac_command;

typedef struct {
    double period;           /* s, 1 / flap frequency */
    double v_limit;          /* V, amplitudes are clamped to [0, v_limit] */
    double watchdog_timeout; /* s */
    double watchdog_ramp;    /* s */
    int32_t max_lead_cycles; /* commands further ahead than this are refused (too early) */
} dac_config;

typedef struct {
    uint64_t commands, applied, late, missed, too_early, superseded, ignored_killed, kills;
    uint64_t cycles, watchdog;
    uint64_t bad[DAC_ERR_COUNT];
} dac_counters;

typedef struct {
    int used;
    dac_command cmd;
} dac_slot;

typedef struct {
    dac_config cfg;
    dac_state state;
    int64_t k_next;
    double amplitudes[DAC_CHANNELS];
    double last_arrival;
    int64_t last_seq;
    double trip_t;                       /* DAC time of the last trip */
    double trip_amplitudes[DAC_CHANNELS]; /* held at that trip */
    uint32_t latched_flags;              /* flags of the command applied last (0 before one) */
    dac_counters counters;
    dac_slot pending[DAC_MAX_LEAD + 1];
    uint8_t key[64];      /* the DAC link's key (dac_set_key); key_len 0: a plain link */
    size_t key_len;
    uint64_t session;     /* this DAC session (drawn by the port at start) */
    double last_sent_at;  /* sent_at of the last authenticated command accepted */
} dac_core;

/* 0, or -1 if the configuration is out of range */
int dac_init(dac_core *d, const dac_config *cfg, double t0);

/* an authenticated link (docs/protocol.md, "Authenticated DAC link"): every command must be
 * sealed for `session` with `key` (16 to 64 bytes) and later than the last accepted, every
 * sync goes out sealed. Call after dac_init; 0, or -1 for a key length out of range */
int dac_set_key(dac_core *d, const uint8_t *key, size_t len, uint64_t session);

dac_error dac_decode_command(const uint8_t *buf, size_t len, dac_command *out);

/* a datagram that arrived at DAC time t; returns its decode result (counted when bad) and
 * sets *changed when the amplitudes changed at once (a kill) */
dac_error dac_on_datagram(dac_core *d, const uint8_t *buf, size_t len, double t, int *changed);

void dac_on_command(dac_core *d, const dac_command *cmd, double t, int *changed);

/* DAC time (s) at which the next cycle starts */
double dac_next_cycle_time(const dac_core *d);

/* start the next cycle: latch, watchdog; returns its index, sets *changed */
int64_t dac_start_cycle(dac_core *d, int *changed);

/* the sync message of cycle k (just started) into buf, sealed on an authenticated link;
 * returns its length (0: cap too small) */
size_t dac_encode_sync(const dac_core *d, int64_t k, uint8_t *buf, size_t cap);

/* ["A", 1, cycle, dac_time, [V1..V4], state, flags, applied, late, missed, watchdog]: what
 * cycle k (just started) drives, for a port that forwards it to an actuator model (the POSIX
 * port's --amplitudes): the amplitudes (V) latched or ramped at its start, the state's name,
 * the flags of the command applied last and the counters of the sync message */
size_t dac_encode_amplitudes(const dac_core *d, int64_t k, uint8_t *buf, size_t cap);

#endif
