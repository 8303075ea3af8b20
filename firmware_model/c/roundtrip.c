/*
 * Round-trip check of the generated packing code (thmas.c, from thmas.dbc) against frames
 * encoded by the Python codec: reads lines "ID HEXDATA", unpacks each frame with the
 * generated code, packs it again and prints "ID HEXDATA | decoded signals crc_ok=0|1", the
 * last checking the frame's E2E CRC (CRC-8 SAE J1850 over the ID and the other bytes; "-" for
 * CiA 301's unprotected NMT, heartbeat and SDO). Module frames use ID = base + node-ID
 * (1..127), as the DBC's comments say.
 */
#include <stdio.h>
#include <string.h>

#include "thmas.h"

static int parse_hex(const char *hex, uint8_t *out, size_t max) {
    size_t n = strlen(hex);
    if (n % 2 != 0 || n / 2 > max) {
        return -1;
    }
    for (size_t i = 0; i < n / 2; i++) {
        unsigned v;
        if (sscanf(hex + 2 * i, "%2x", &v) != 1) {
            return -1;
        }
        out[i] = (uint8_t)v;
    }
    return (int)(n / 2);
}

/* CRC-8 SAE J1850 (poly 0x1D, init 0xFF, final xor 0xFF) over the 11-bit ID (2 bytes,
 * little-endian) and every data byte but the CRC itself (the last one). */
static uint8_t e2e_crc(unsigned id, const uint8_t *data, int len) {
    uint8_t crc = 0xFFu;
    uint8_t bytes[10];
    int n = 0;
    bytes[n++] = (uint8_t)(id & 0xFFu);
    bytes[n++] = (uint8_t)(id >> 8);
    for (int i = 0; i < len - 1; i++) {
        bytes[n++] = data[i];
    }
    for (int i = 0; i < n; i++) {
        crc ^= bytes[i];
        for (int b = 0; b < 8; b++) {
            unsigned shifted = (unsigned)crc << 1;
            crc = (uint8_t)((crc & 0x80u) ? (shifted ^ 0x1Du) : shifted);
        }
    }
    return (uint8_t)(crc ^ 0xFFu);
}

static void print_frame(unsigned id, const uint8_t *data, int len) {
    printf("%03X ", id);
    for (int i = 0; i < len; i++) {
        printf("%02x", data[i]);
    }
}

int main(void) {
    char line[256];
    char hex[64];
    unsigned id;
    while (fgets(line, sizeof line, stdin) != NULL) {
        uint8_t in[8] = {0};
        uint8_t out[8] = {0};
        if (sscanf(line, "%x %63s", &id, hex) != 2) {
            continue;
        }
        int len = parse_hex(hex, in, sizeof in);
        int packed = -1;
        int plain = 0; /* a CiA 301 frame: no E2E CRC */
        char text[160] = "";
        if (id == THMAS_SYNC_FRAME_ID) {
            struct thmas_sync_t m;
            thmas_sync_unpack(&m, in, (size_t)len);
            packed = thmas_sync_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "segment=%u k=%u mask=%llu", m.segment, m.k,
                     (unsigned long long)m.active_mask);
        } else if (id == THMAS_NMT_FRAME_ID) {
            struct thmas_nmt_t m;
            thmas_nmt_unpack(&m, in, (size_t)len);
            packed = thmas_nmt_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "command=%u node=%u", m.command, m.node);
            plain = 1;
        } else if (id == THMAS_REF_FRAME_ID) {
            struct thmas_ref_t m;
            thmas_ref_unpack(&m, in, (size_t)len);
            packed = thmas_ref_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "x_l=%.9g m=%u sigma=%u alive=%u", (double)m.x_l, m.m,
                     m.sigma, m.alive);
        } else if (id == THMAS_GAIN_FRAME_ID) {
            struct thmas_gain_t m;
            thmas_gain_unpack(&m, in, (size_t)len);
            packed = thmas_gain_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "k_fb=%.9g n=%u topology=%u quantised=%u alive=%u",
                     (double)m.k_fb, m.n_followers, m.topology, m.quantised, m.alive);
        } else if (id == THMAS_SAFE_FRAME_ID) {
            struct thmas_safe_t m;
            thmas_safe_unpack(&m, in, (size_t)len);
            packed = thmas_safe_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "target=%u", m.target);
        } else if (id > THMAS_EMCY_FRAME_ID && id <= THMAS_EMCY_FRAME_ID + 127u) {
            struct thmas_emcy_t m;
            thmas_emcy_unpack(&m, in, (size_t)len);
            packed = thmas_emcy_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "code=%u register=%u state=%u k=%u alive=%u",
                     m.error_code, m.error_register, m.nmt_state, m.k, m.alive);
        } else if (id > THMAS_HEARTBEAT_FRAME_ID && id <= THMAS_HEARTBEAT_FRAME_ID + 127u) {
            struct thmas_heartbeat_t m;
            thmas_heartbeat_unpack(&m, in, (size_t)len);
            packed = thmas_heartbeat_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "state=%u", m.state);
            plain = 1;
        } else if ((id > THMAS_SDO_REQUEST_FRAME_ID && id <= THMAS_SDO_REQUEST_FRAME_ID + 127u) ||
                   (id > THMAS_SDO_RESPONSE_FRAME_ID && id <= THMAS_SDO_RESPONSE_FRAME_ID + 127u)) {
            struct thmas_sdo_request_t m; /* both SDO frames have this layout */
            thmas_sdo_request_unpack(&m, in, (size_t)len);
            packed = thmas_sdo_request_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "command=%u index=%u sub=%u data=%lu", m.command, m.index,
                     m.subindex, (unsigned long)m.data);
            plain = 1;
        } else if (id > THMAS_STATE_FRAME_ID && id <= THMAS_STATE_FRAME_ID + 127u) {
            struct thmas_state_t m;
            thmas_state_unpack(&m, in, (size_t)len);
            packed = thmas_state_pack(out, &m, sizeof out);
            snprintf(text, sizeof text, "x=%.9g k=%u n=%d op=%u safe=%u fault=%u alive=%u",
                     (double)m.x, m.k, m.n_applied, m.operational, m.safe, m.fault, m.alive);
        }
        if (packed < 0) {
            printf("%03X error\n", id);
            continue;
        }
        print_frame(id, out, packed);
        if (plain) {
            printf(" | %s crc_ok=-\n", text);
        } else {
            printf(" | %s crc_ok=%d\n", text, e2e_crc(id, in, len) == in[len - 1]);
        }
    }
    return 0;
}
