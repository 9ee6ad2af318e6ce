/* DAC target core (see dac_core.h): msgpack decoding of exactly the command's shape,
 * latching, watchdog, kill latch, counters, the sync message. C99, no OS, no allocation. */
#include "dac_core.h"

#include "dac_auth.h"

#include <float.h>
#include <string.h>

const char *const dac_error_names[DAC_ERR_COUNT] = {
    "ok",       "oversized", "short",        "malformed", "wrong_type",
    "wrong_version", "bad_field", "out_of_range", "non_finite", "unauthenticated",
    "other_session", "replayed"};

const char *const dac_state_names[4] = {"idle", "active", "tripped", "killed"};

/* ------------------------------------------------------------------ msgpack, reading */

#define MP_MAX_ARRAY 16 /* protocol.dac: max_array_len */
#define MP_MAX_STR 8    /* max_str_len */
#define MP_MAX_DEPTH 256

typedef enum { MP_NIL, MP_BOOL, MP_INT, MP_UINT, MP_FLOAT, MP_STR, MP_ARRAY, MP_EMPTY } mp_type;

typedef struct {
    mp_type type;
    int64_t i;   /* MP_INT, MP_BOOL */
    uint64_t u;  /* MP_UINT: above INT64_MAX */
    double f;    /* MP_FLOAT */
    const uint8_t *s;
    uint32_t len; /* MP_STR bytes, MP_ARRAY elements */
} mp_val;

static uint64_t be(const uint8_t *p, int n) {
    uint64_t v = 0;
    for (int i = 0; i < n; i++)
        v = (v << 8) | p[i];
    return v;
}

/* strict UTF-8, as Python decodes it (no overlong forms, no surrogates, <= U+10FFFF) */
static int utf8_ok(const uint8_t *s, uint32_t n) {
    uint32_t i = 0;
    while (i < n) {
        uint8_t c = s[i];
        uint32_t need, cp;
        if (c < 0x80) {
            i++;
            continue;
        } else if (c >= 0xC2 && c <= 0xDF) {
            need = 1;
            cp = c & 0x1Fu;
        } else if (c >= 0xE0 && c <= 0xEF) {
            need = 2;
            cp = c & 0x0Fu;
        } else if (c >= 0xF0 && c <= 0xF4) {
            need = 3;
            cp = c & 0x07u;
        } else {
            return 0;
        }
        if (i + need >= n)
            return 0;
        for (uint32_t k = 1; k <= need; k++) {
            if ((s[i + k] & 0xC0) != 0x80)
                return 0;
            cp = (cp << 6) | (s[i + k] & 0x3Fu);
        }
        if ((need == 2 && (cp < 0x800 || (cp >= 0xD800 && cp <= 0xDFFF))) ||
            (need == 3 && (cp < 0x10000 || cp > 0x10FFFF)))
            return 0;
        i += need + 1;
    }
    return 1;
}

/* read one value's head at *p (an array's elements follow it); 0, or -1 if malformed.
 * Types outside the command's shape (ext, non-empty bin and map) are malformed here. */
static int mp_head(const uint8_t **p, const uint8_t *end, mp_val *v) {
    const uint8_t *q = *p;
    if (q >= end)
        return -1;
    uint8_t c = *q++;
    uint32_t n = 0;
    int w = 0;
    memset(v, 0, sizeof *v);
    if (c <= 0x7F) {
        v->type = MP_INT;
        v->i = c;
    } else if (c >= 0xE0) {
        v->type = MP_INT;
        v->i = (int8_t)c;
    } else if ((c & 0xF0) == 0x80 || c == 0xDE || c == 0xDF) { /* map: only the empty one */
        w = c == 0xDE ? 2 : (c == 0xDF ? 4 : 0);
        if (end - q < w)
            return -1;
        n = w ? (uint32_t)be(q, w) : (c & 0x0Fu);
        q += w;
        if (n != 0)
            return -1;
        v->type = MP_EMPTY;
    } else if ((c & 0xF0) == 0x90 || c == 0xDC || c == 0xDD) {
        w = c == 0xDC ? 2 : (c == 0xDD ? 4 : 0);
        if (end - q < w)
            return -1;
        n = w ? (uint32_t)be(q, w) : (c & 0x0Fu);
        q += w;
        if (n > MP_MAX_ARRAY)
            return -1;
        v->type = MP_ARRAY;
        v->len = n;
    } else if ((c & 0xE0) == 0xA0 || c == 0xD9 || c == 0xDA || c == 0xDB) {
        w = c == 0xD9 ? 1 : (c == 0xDA ? 2 : (c == 0xDB ? 4 : 0));
        if (end - q < w)
            return -1;
        n = w ? (uint32_t)be(q, w) : (c & 0x1Fu);
        q += w;
        if (n > MP_MAX_STR || (uint32_t)(end - q) < n || !utf8_ok(q, n))
            return -1;
        v->type = MP_STR;
        v->s = q;
        v->len = n;
        q += n;
    } else if (c == 0xC0) {
        v->type = MP_NIL;
    } else if (c == 0xC2 || c == 0xC3) {
        v->type = MP_BOOL;
        v->i = c == 0xC3;
    } else if (c >= 0xC4 && c <= 0xC6) { /* bin: only the empty one */
        w = 1 << (c - 0xC4);
        if (end - q < w || be(q, w) != 0)
            return -1;
        q += w;
        v->type = MP_EMPTY;
    } else if (c == 0xCA || c == 0xCB) {
        w = c == 0xCA ? 4 : 8;
        if (end - q < w)
            return -1;
        uint64_t bits = be(q, w);
        q += w;
        v->type = MP_FLOAT;
        if (w == 4) {
            uint32_t b32 = (uint32_t)bits;
            float f;
            memcpy(&f, &b32, 4);
            v->f = (double)f;
        } else {
            memcpy(&v->f, &bits, 8);
        }
    } else if (c >= 0xCC && c <= 0xCF) {
        w = 1 << (c - 0xCC);
        if (end - q < w)
            return -1;
        uint64_t u = be(q, w);
        q += w;
        if (u > (uint64_t)INT64_MAX) {
            v->type = MP_UINT;
            v->u = u;
        } else {
            v->type = MP_INT;
            v->i = (int64_t)u;
        }
    } else if (c >= 0xD0 && c <= 0xD3) {
        w = 1 << (c - 0xD0);
        if (end - q < w)
            return -1;
        uint64_t u = be(q, w);
        q += w;
        v->type = MP_INT;
        if (w == 1)
            v->i = (int8_t)u;
        else if (w == 2)
            v->i = (int16_t)u;
        else if (w == 4)
            v->i = (int32_t)u;
        else
            memcpy(&v->i, &u, 8);
    } else {
        return -1; /* 0xC1, ext */
    }
    *p = q;
    return 0;
}

/* skip one whole value (an array with its elements) */
static int mp_skip(const uint8_t **p, const uint8_t *end, int depth) {
    mp_val v;
    if (depth > MP_MAX_DEPTH || mp_head(p, end, &v))
        return -1;
    if (v.type == MP_ARRAY)
        for (uint32_t i = 0; i < v.len; i++)
            if (mp_skip(p, end, depth + 1))
                return -1;
    return 0;
}

/* one field: its head, and the rest of it skipped when it is an array */
static void mp_field(const uint8_t **p, const uint8_t *end, mp_val *v) {
    const uint8_t *start = *p;
    mp_head(p, end, v);
    if (v->type == MP_ARRAY && v->len) {
        *p = start;
        mp_skip(p, end, 0);
    }
}

static int finite(double x) { return x == x && x - x == 0.0; }

/* _float of protocol.dac: a number (not a bool), finite, within [lo, hi] */
static dac_error mp_float(const mp_val *v, double lo, double hi, double *out) {
    double x;
    if (v->type == MP_INT)
        x = (double)v->i;
    else if (v->type == MP_UINT)
        x = (double)v->u;
    else if (v->type == MP_FLOAT)
        x = v->f;
    else
        return DAC_ERR_BAD_FIELD;
    if (!finite(x))
        return DAC_ERR_NON_FINITE;
    if (!(lo <= x && x <= hi))
        return DAC_ERR_OUT_OF_RANGE;
    *out = x;
    return DAC_OK;
}

/* _int of protocol.dac: an integer (not a bool) within [0, hi] */
static dac_error mp_uint(const mp_val *v, uint64_t hi, uint64_t *out) {
    if (v->type == MP_UINT)
        return DAC_ERR_OUT_OF_RANGE;
    if (v->type != MP_INT)
        return DAC_ERR_BAD_FIELD;
    if (v->i < 0 || (uint64_t)v->i > hi)
        return DAC_ERR_OUT_OF_RANGE;
    *out = (uint64_t)v->i;
    return DAC_OK;
}

dac_error dac_decode_command(const uint8_t *buf, size_t len, dac_command *out) {
    if (len > DAC_MAX_MESSAGE)
        return DAC_ERR_OVERSIZED;
    if (len == 0)
        return DAC_ERR_SHORT;
    const uint8_t *p = buf, *end = buf + len;
    if (mp_skip(&p, end, 0) || p != end) /* all of it parses, with nothing after it */
        return DAC_ERR_MALFORMED;
    p = buf;
    mp_val top, f[7];
    mp_head(&p, end, &top);
    if (top.type != MP_ARRAY || top.len < 2)
        return DAC_ERR_MALFORMED;
    mp_field(&p, end, &f[0]);
    if (f[0].type != MP_STR || f[0].len != 1 || f[0].s[0] != 'C')
        return DAC_ERR_WRONG_TYPE;
    mp_field(&p, end, &f[1]);
    if (f[1].type != MP_INT || f[1].i != 1)
        return DAC_ERR_WRONG_VERSION;
    if (top.len != 7)
        return DAC_ERR_MALFORMED;
    mp_field(&p, end, &f[2]);
    mp_field(&p, end, &f[3]);
    const uint8_t *amps = p;
    mp_field(&p, end, &f[4]);
    mp_field(&p, end, &f[5]);
    mp_field(&p, end, &f[6]);
    if (f[4].type != MP_ARRAY || f[4].len != DAC_CHANNELS)
        return DAC_ERR_BAD_FIELD;
    mp_val a;
    mp_head(&amps, end, &a); /* the amplitudes' array head */
    for (int i = 0; i < DAC_CHANNELS; i++) {
        mp_field(&amps, end, &a);
        dac_error e = mp_float(&a, 0.0, DAC_MAX_AMPLITUDE, &out->amplitudes[i]);
        if (e)
            return e;
    }
    uint64_t flags, seq, cycle;
    dac_error e = mp_uint(&f[5], 0xFFFFFFFFu, &flags);
    if (e)
        return e;
    if (flags & ~(uint64_t)(DAC_FLAG_ENABLE | DAC_FLAG_KILL | DAC_FLAG_LAND))
        return DAC_ERR_BAD_FIELD;
    if ((e = mp_uint(&f[2], 0xFFFFFFFFu, &seq)) != DAC_OK)
        return e;
    if ((e = mp_uint(&f[3], (uint64_t)INT64_MAX, &cycle)) != DAC_OK)
        return e;
    if ((e = mp_float(&f[6], -DBL_MAX, DBL_MAX, &out->sent_at)) != DAC_OK)
        return e;
    out->flags = (uint32_t)flags;
    out->seq = (uint32_t)seq;
    out->cycle = (int64_t)cycle;
    return DAC_OK;
}

/* ------------------------------------------------------------------ msgpack, writing */

static size_t put_int(uint8_t *b, int64_t v) {
    if (v >= 0 && v < 128) {
        b[0] = (uint8_t)v;
        return 1;
    }
    if (v < 0 && v >= -32) {
        b[0] = (uint8_t)(0xE0 | (v + 32));
        return 1;
    }
    uint8_t tag;
    int w;
    if (v >= 0) {
        w = v <= 0xFF ? 1 : (v <= 0xFFFF ? 2 : (v <= 0xFFFFFFFFLL ? 4 : 8));
        tag = (uint8_t)(0xCC + (w == 1 ? 0 : (w == 2 ? 1 : (w == 4 ? 2 : 3))));
    } else {
        w = v >= -128 ? 1 : (v >= -32768 ? 2 : (v >= -2147483648LL ? 4 : 8));
        tag = (uint8_t)(0xD0 + (w == 1 ? 0 : (w == 2 ? 1 : (w == 4 ? 2 : 3))));
    }
    b[0] = tag;
    uint64_t u = (uint64_t)v;
    for (int i = 0; i < w; i++)
        b[1 + i] = (uint8_t)(u >> (8 * (w - 1 - i)));
    return (size_t)w + 1;
}

static size_t put_double(uint8_t *b, double x) {
    uint64_t u;
    memcpy(&u, &x, 8);
    b[0] = 0xCB;
    for (int i = 0; i < 8; i++)
        b[1 + i] = (uint8_t)(u >> (8 * (7 - i)));
    return 9;
}

size_t dac_encode_sync(const dac_core *d, int64_t k, uint8_t *buf, size_t cap) {
    uint8_t tmp[96 + DAC_AUTH_OVERHEAD];
    size_t n = 0;
    const dac_counters *c = &d->counters;
    tmp[n++] = 0x99; /* array of 9 */
    tmp[n++] = 0xA1;
    tmp[n++] = 'S';
    n += put_int(tmp + n, 1);
    n += put_int(tmp + n, k);
    n += put_double(tmp + n, (double)k * d->cfg.period);
    n += put_int(tmp + n, (int64_t)c->applied);
    n += put_int(tmp + n, (int64_t)c->late);
    n += put_int(tmp + n, (int64_t)c->missed);
    n += put_int(tmp + n, (int64_t)c->watchdog);
    n += put_int(tmp + n, d->last_seq);
    if (d->key_len) {
        size_t m = n;
        for (int i = 0; i < DAC_AUTH_SESSION; i++)
            tmp[n++] = (uint8_t)(d->session >> (56 - 8 * i));
        dac_auth_tag(d->key, d->key_len, tmp, m, d->session, tmp + n);
        n += DAC_AUTH_TAG;
    }
    if (n > cap)
        return 0;
    memcpy(buf, tmp, n);
    return n;
}

size_t dac_encode_amplitudes(const dac_core *d, int64_t k, uint8_t *buf, size_t cap) {
    uint8_t tmp[128];
    size_t n = 0;
    const dac_counters *c = &d->counters;
    const char *state = dac_state_names[d->state];
    size_t len = strlen(state);
    tmp[n++] = 0x9B; /* array of 11 */
    tmp[n++] = 0xA1;
    tmp[n++] = 'A';
    n += put_int(tmp + n, 1);
    n += put_int(tmp + n, k);
    n += put_double(tmp + n, (double)k * d->cfg.period);
    tmp[n++] = 0x94;
    for (int i = 0; i < DAC_CHANNELS; i++)
        n += put_double(tmp + n, d->amplitudes[i]);
    tmp[n++] = (uint8_t)(0xA0 | len); /* fixstr */
    memcpy(tmp + n, state, len);
    n += len;
    n += put_int(tmp + n, (int64_t)d->latched_flags);
    n += put_int(tmp + n, (int64_t)c->applied);
    n += put_int(tmp + n, (int64_t)c->late);
    n += put_int(tmp + n, (int64_t)c->missed);
    n += put_int(tmp + n, (int64_t)c->watchdog);
    if (n > cap)
        return 0;
    memcpy(buf, tmp, n);
    return n;
}

/* ------------------------------------------------------------------ the DAC */

int dac_init(dac_core *d, const dac_config *cfg, double t0) {
    if (!(cfg->period > 0.0) || !(cfg->v_limit >= 0.0) || !(cfg->watchdog_timeout > 0.0) ||
        !(cfg->watchdog_ramp >= 0.0) || cfg->max_lead_cycles < 1 ||
        cfg->max_lead_cycles > DAC_MAX_LEAD)
        return -1;
    memset(d, 0, sizeof *d);
    d->cfg = *cfg;
    d->state = DAC_IDLE;
    double s = t0 / cfg->period - 1e-9;
    int64_t k = (int64_t)s;
    if ((double)k < s)
        k++; /* ceil */
    d->k_next = k > 0 ? k : 0;
    d->last_seq = -1;
    return 0;
}

double dac_next_cycle_time(const dac_core *d) { return (double)d->k_next * d->cfg.period; }

static void clear_pending(dac_core *d) {
    for (int i = 0; i <= DAC_MAX_LEAD; i++)
        d->pending[i].used = 0;
}

void dac_on_command(dac_core *d, const dac_command *cmd, double t, int *changed) {
    dac_counters *c = &d->counters;
    *changed = 0;
    c->commands++;
    if (d->state == DAC_KILLED) {
        if (cmd->flags & (DAC_FLAG_ENABLE | DAC_FLAG_KILL)) {
            c->ignored_killed++;
            return;
        }
        d->state = DAC_IDLE; /* a disarm clears the kill latch */
    }
    if (cmd->flags & DAC_FLAG_KILL) {
        c->kills++;
        d->state = DAC_KILLED;
        clear_pending(d);
        for (int i = 0; i < DAC_CHANNELS; i++) {
            if (d->amplitudes[i] != 0.0)
                *changed = 1;
            d->amplitudes[i] = 0.0;
        }
        return;
    }
    if (cmd->cycle < d->k_next) {
        c->late++; /* refused: it neither feeds the watchdog nor activates */
        return;
    }
    if (cmd->cycle > d->k_next + d->cfg.max_lead_cycles) {
        c->too_early++;
        return;
    }
    d->last_arrival = t; /* only an accepted command feeds the watchdog */
    d->state = DAC_ACTIVE;
    dac_slot *s = &d->pending[cmd->cycle % (DAC_MAX_LEAD + 1)];
    if (s->used && s->cmd.cycle == cmd->cycle)
        c->superseded++;
    s->used = 1;
    s->cmd = *cmd; /* the newest arrival for a cycle wins */
}

int dac_set_key(dac_core *d, const uint8_t *key, size_t len, uint64_t session) {
    if (len < 16 || len > sizeof d->key)
        return -1;
    memcpy(d->key, key, len);
    d->key_len = len;
    d->session = session;
    d->last_sent_at = -DBL_MAX;
    return 0;
}

/* an authenticated datagram's check: its tag; the message's length in *len, its session */
static dac_error unseal(const dac_core *d, const uint8_t *buf, size_t *len, uint64_t *session) {
    if (*len <= DAC_AUTH_OVERHEAD)
        return DAC_ERR_UNAUTHENTICATED;
    size_t m = *len - DAC_AUTH_OVERHEAD;
    uint8_t tag[DAC_AUTH_TAG];
    *session = be(buf + m, DAC_AUTH_SESSION);
    dac_auth_tag(d->key, d->key_len, buf, m, *session, tag);
    if (!dac_auth_equal(tag, buf + m + DAC_AUTH_SESSION))
        return DAC_ERR_UNAUTHENTICATED;
    *len = m;
    return DAC_OK;
}

dac_error dac_on_datagram(dac_core *d, const uint8_t *buf, size_t len, double t, int *changed) {
    dac_command cmd;
    uint64_t session = 0;
    dac_error e = d->key_len ? unseal(d, buf, &len, &session) : DAC_OK;
    *changed = 0;
    if (!e)
        e = dac_decode_command(buf, len, &cmd);
    if (!e && d->key_len) {
        if (session != d->session)
            e = DAC_ERR_OTHER_SESSION;
        else if (!(cmd.sent_at > d->last_sent_at))
            e = DAC_ERR_REPLAYED;
        else
            d->last_sent_at = cmd.sent_at;
    }
    if (e) {
        d->counters.bad[e]++;
        return e;
    }
    dac_on_command(d, &cmd, t, changed);
    return DAC_OK;
}

int64_t dac_start_cycle(dac_core *d, int *changed) {
    int64_t k = d->k_next;
    double t_k = (double)k * d->cfg.period;
    double old[DAC_CHANNELS];
    memcpy(old, d->amplitudes, sizeof old);
    d->k_next = k + 1;
    d->counters.cycles++;
    dac_slot *s = &d->pending[k % (DAC_MAX_LEAD + 1)];
    int have = s->used && s->cmd.cycle == k;
    if (d->state == DAC_ACTIVE) {
        if (t_k - d->last_arrival > d->cfg.watchdog_timeout) {
            d->state = DAC_TRIPPED;
            d->counters.watchdog++;
            d->trip_t = t_k;
            memcpy(d->trip_amplitudes, d->amplitudes, sizeof old);
        } else if (!have) {
            d->counters.missed++;
        } else {
            d->counters.applied++;
            d->last_seq = s->cmd.seq;
            d->latched_flags = s->cmd.flags;
            for (int i = 0; i < DAC_CHANNELS; i++) {
                double a = s->cmd.amplitudes[i]; /* min(max(0, a), v_limit) */
                a = a > 0.0 ? a : 0.0;
                a = d->cfg.v_limit < a ? d->cfg.v_limit : a;
                d->amplitudes[i] = (s->cmd.flags & DAC_FLAG_ENABLE) ? a : 0.0;
            }
        }
    }
    if (d->state == DAC_TRIPPED) {
        double ramp = d->cfg.watchdog_ramp, frac = 0.0;
        if (ramp > 0.0) {
            frac = 1.0 - (t_k - d->trip_t) / ramp;
            frac = frac > 0.0 ? frac : 0.0;
        }
        for (int i = 0; i < DAC_CHANNELS; i++)
            d->amplitudes[i] = d->trip_amplitudes[i] * frac;
    }
    if (have)
        s->used = 0;
    *changed = 0;
    for (int i = 0; i < DAC_CHANNELS; i++)
        if (old[i] != d->amplitudes[i])
            *changed = 1;
    return k;
}
