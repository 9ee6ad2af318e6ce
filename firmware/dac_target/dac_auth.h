/* The DAC link's authentication (docs/protocol.md, "Authenticated DAC link"; the Python
 * reference is protocol/dac_auth.py): SHA-256 (FIPS 180-4), HMAC-SHA256 (RFC 2104) and the
 * 16-byte tag over DOMAIN || message || session (8 bytes, big-endian). No OS dependency.
 */
#ifndef DAC_AUTH_H
#define DAC_AUTH_H

#include <stddef.h>
#include <stdint.h>

#define DAC_AUTH_TAG 16
#define DAC_AUTH_SESSION 8
#define DAC_AUTH_OVERHEAD (DAC_AUTH_SESSION + DAC_AUTH_TAG)
#define DAC_AUTH_MAX_KEY 64 /* bytes; a longer key is refused (the Python side hashes it) */

typedef struct {
    uint32_t h[8];
    uint64_t bytes;
    uint8_t block[64];
    size_t fill;
} dac_sha256;

void dac_sha256_init(dac_sha256 *s);
void dac_sha256_update(dac_sha256 *s, const uint8_t *p, size_t n);
void dac_sha256_final(dac_sha256 *s, uint8_t out[32]);

/* HMAC-SHA256(key, DOMAIN || msg || session)[:16] into tag; key_len <= DAC_AUTH_MAX_KEY */
void dac_auth_tag(const uint8_t *key, size_t key_len, const uint8_t *msg, size_t len,
                  uint64_t session, uint8_t tag[DAC_AUTH_TAG]);

/* 1 when the two tags are equal (compared in constant time) */
int dac_auth_equal(const uint8_t *a, const uint8_t *b);

#endif
