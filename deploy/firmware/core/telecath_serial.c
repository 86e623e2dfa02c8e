/* telecath serial protocol core: see telecath_serial.h and docs/serial.md. */
#include "telecath_serial.h"

#include <string.h>

uint16_t tc_crc16(const uint8_t *data, size_t n) {
    uint16_t crc = 0xFFFFu; /* CRC-16/CCITT-FALSE: poly 0x1021, no reflection, no xor out */
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (int b = 0; b < 8; b++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

size_t tc_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

size_t tc_cobs_decode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0 || i + code - 1u > n) return (size_t)-1;
        for (uint8_t k = 1; k < code; k++) {
            if (in[i] == 0) return (size_t)-1;
            out[o++] = in[i++];
        }
        if (code < 0xFF && i < n) out[o++] = 0;
    }
    return o;
}

size_t tc_encode_frame(uint8_t type, uint16_t seq, uint8_t flags, const uint8_t *payload, size_t n, uint8_t *out) {
    uint8_t raw[TC_MAX_RAW];
    if (n > TC_MAX_PAYLOAD) return 0;
    raw[0] = TC_PROTOCOL_VERSION;
    raw[1] = type;
    raw[2] = (uint8_t)(seq & 0xFFu);
    raw[3] = (uint8_t)(seq >> 8);
    raw[4] = flags;
    if (n) memcpy(raw + TC_HEADER_SIZE, payload, n);
    uint16_t crc = tc_crc16(raw, TC_HEADER_SIZE + n);
    raw[TC_HEADER_SIZE + n] = (uint8_t)(crc & 0xFFu);
    raw[TC_HEADER_SIZE + n + 1] = (uint8_t)(crc >> 8);
    size_t len = tc_cobs_encode(raw, TC_HEADER_SIZE + n + TC_CRC_SIZE, out);
    out[len++] = 0;
    return len;
}

void tc_decoder_init(tc_decoder *d) { memset(d, 0, sizeof *d); }

static int reject(tc_decoder *d, tc_frame_error why) {
    d->errors[why]++;
    d->resyncs++;
    return -1 - (int)why;
}

static int finish(tc_decoder *d, tc_frame *out) {
    uint8_t raw[TC_MAX_ENCODED];
    size_t n = tc_cobs_decode(d->buf, d->len, raw);
    d->len = 0;
    if (n == (size_t)-1) return reject(d, TC_FRAME_COBS);
    if (n < TC_HEADER_SIZE + TC_CRC_SIZE) return reject(d, TC_FRAME_SHORT);
    uint16_t crc = (uint16_t)(raw[n - 2] | (uint16_t)raw[n - 1] << 8);
    if (tc_crc16(raw, n - TC_CRC_SIZE) != crc) return reject(d, TC_FRAME_CRC);
    if (raw[0] != TC_PROTOCOL_VERSION) return reject(d, TC_FRAME_VERSION);
    out->type = raw[1];
    out->seq = (uint16_t)(raw[2] | (uint16_t)raw[3] << 8);
    out->flags = raw[4];
    out->payload_len = n - TC_HEADER_SIZE - TC_CRC_SIZE;
    memcpy(out->payload, raw + TC_HEADER_SIZE, out->payload_len);
    d->frames++;
    return 1;
}

int tc_decoder_feed(tc_decoder *d, uint8_t byte, tc_frame *out) {
    if (byte == 0) {
        if (d->skipping) {
            d->skipping = 0;
            return 0;
        }
        if (d->len == 0) return 0; /* an empty frame: a sender flushing the line */
        return finish(d, out);
    }
    if (d->skipping) return 0;
    if (d->len >= TC_MAX_ENCODED) {
        d->len = 0;
        d->skipping = 1;
        return reject(d, TC_FRAME_OVERSIZE);
    }
    d->buf[d->len++] = byte;
    return 0;
}

/* ------------------------------------------------------------------------------------------ codec */
const char *tc_layout(uint8_t type) {
    switch (type) {
    case TC_PING: return "I*";
    case TC_PONG: return "HBI*";
    case TC_CONFIG_GET: return "B";
    case TC_ERROR: return "HBBB";
    case TC_FOLLOWER_SETPOINT: return "fffffffffffffffBI";
    case TC_HOLD: return "";
    case TC_HOME_START: return "";
    case TC_HOMING_STATUS: return "HBBB";
    case TC_FOLLOWER_STATE: return "IHiiiiiBBBBBBBBHB";
    case TC_DRIVE_CONFIG: return "HBffffff";
    case TC_MASTER_TORQUE: return "hhhB";
    case TC_MASTER_STATE: return "IHiiiBB";
    case TC_AXIS_CONFIG: return "HBff";
    default: return NULL;
    }
}

static size_t field_size(char code) {
    switch (code) {
    case 'I': case 'i': case 'f': return 4;
    case 'H': case 'h': return 2;
    case 'B': return 1;
    default: return 0;
    }
}

static uint32_t get_le(const uint8_t *p, size_t n) {
    uint32_t v = 0;
    for (size_t k = 0; k < n; k++) v |= (uint32_t)p[k] << (8 * k);
    return v;
}

static void put_le(uint8_t *p, uint32_t v, size_t n) {
    for (size_t k = 0; k < n; k++) p[k] = (uint8_t)(v >> (8 * k));
}

int tc_unpack(uint8_t type, const uint8_t *payload, size_t n, tc_message *m) {
    const char *layout = tc_layout(type);
    size_t fixed = 0, at = 0;
    if (layout == NULL) return TC_E_UNKNOWN_TYPE;
    for (const char *c = layout; *c && *c != '*'; c++) fixed += field_size(*c);
    int has_tail = strchr(layout, '*') != NULL;
    if (n < fixed || (!has_tail && n != fixed) || (has_tail && n - fixed > TC_MAX_TAIL)) return TC_E_BAD_LENGTH;
    m->n_values = 0;
    for (const char *c = layout; *c && *c != '*'; c++) {
        size_t size = field_size(*c);
        uint32_t raw = get_le(payload + at, size);
        tc_value v;
        switch (*c) {
        case 'f': memcpy(&v.f, &raw, sizeof v.f); break;
        case 'i': v.i = (int32_t)raw; break;
        case 'h': v.i = (int16_t)(uint16_t)raw; break;
        default: v.i = (int64_t)raw; break;
        }
        m->values[m->n_values++] = v;
        at += size;
    }
    m->tail_len = has_tail ? n - fixed : 0;
    if (m->tail_len) memcpy(m->tail, payload + fixed, m->tail_len);
    return 0;
}

size_t tc_pack(uint8_t type, const tc_message *m, uint8_t *payload) {
    const char *layout = tc_layout(type);
    size_t at = 0, i = 0;
    if (layout == NULL) return 0;
    for (const char *c = layout; *c && *c != '*'; c++, i++) {
        size_t size = field_size(*c);
        uint32_t raw;
        if (*c == 'f') memcpy(&raw, &m->values[i].f, sizeof raw);
        else raw = (uint32_t)m->values[i].i;
        put_le(payload + at, raw, size);
        at += size;
    }
    if (strchr(layout, '*') != NULL && m->tail_len) {
        memcpy(payload + at, m->tail, m->tail_len);
        at += m->tail_len;
    }
    return at;
}

/* --------------------------------------------------------------------------------------- dispatch */
void tc_endpoint_init(tc_endpoint *e, tc_send_fn send, int (*on_message)(void *, const tc_frame *, const tc_message *, uint8_t *),
                      void *ctx) {
    tc_decoder_init(&e->decoder);
    e->seq = 0;
    e->send = send;
    e->on_message = on_message;
    e->ctx = ctx;
}

uint16_t tc_endpoint_send(tc_endpoint *e, uint8_t type, uint8_t flags, const tc_message *m) {
    uint8_t payload[TC_MAX_PAYLOAD];
    uint8_t out[TC_MAX_ENCODED + 1];
    size_t n = tc_pack(type, m, payload);
    e->seq++;
    size_t len = tc_encode_frame(type, e->seq, flags, payload, n, out);
    if (len) e->send(e->ctx, out, len);
    return e->seq;
}

void tc_endpoint_send_error(tc_endpoint *e, uint16_t request_seq, uint8_t code, uint8_t offending_type, uint8_t detail) {
    tc_message m;
    m.n_values = 4;
    m.tail_len = 0;
    m.values[0].i = request_seq;
    m.values[1].i = code;
    m.values[2].i = offending_type;
    m.values[3].i = detail;
    tc_endpoint_send(e, TC_ERROR, TC_FLAG_RESPONSE, &m);
}

void tc_endpoint_receive(tc_endpoint *e, const uint8_t *bytes, size_t n) {
    static const uint8_t frame_error_code[TC_FRAME_ERRORS] = {TC_E_BAD_FRAME, TC_E_BAD_FRAME, TC_E_BAD_CRC, TC_E_BAD_VERSION,
                                                             TC_E_BAD_FRAME};
    tc_frame frame;
    tc_message m;
    for (size_t i = 0; i < n; i++) {
        int r = tc_decoder_feed(&e->decoder, bytes[i], &frame);
        if (r < 0) {
            tc_endpoint_send_error(e, 0, frame_error_code[-1 - r], 0, 0);
        } else if (r == 1) {
            int err = tc_unpack(frame.type, frame.payload, frame.payload_len, &m);
            uint8_t detail = 0;
            if (err == 0 && frame.type != TC_ERROR) err = e->on_message(e->ctx, &frame, &m, &detail);
            if (err) tc_endpoint_send_error(e, frame.seq, (uint8_t)err, frame.type, detail);
        }
    }
}
