/* telecath serial protocol core (docs/serial.md): CRC-16/CCITT-FALSE, COBS framing with a 0x00
 * delimiter, the frame header, table-driven little-endian message codec and a dispatch skeleton.
 * Portable C99, no dynamic allocation, no I/O: Arduino-compatible (AVR and ARM) and host-testable.
 * The test vectors are transport/serial/vectors.toml. */
#ifndef TELECATH_SERIAL_H
#define TELECATH_SERIAL_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define TC_PROTOCOL_VERSION 2u
#define TC_HEADER_SIZE 5u
#define TC_CRC_SIZE 2u
#define TC_MAX_PAYLOAD 96u
#define TC_MAX_RAW (TC_HEADER_SIZE + TC_MAX_PAYLOAD + TC_CRC_SIZE)
#define TC_MAX_ENCODED (TC_MAX_RAW + (TC_MAX_RAW + 253u) / 254u)
#define TC_MAX_TAIL 32u
#define TC_MAX_FIELDS 24u
#define TC_FLAG_RESPONSE 0x01u

/* message types */
enum {
    TC_PING = 0x01, TC_PONG = 0x02, TC_CONFIG_GET = 0x03, TC_ERROR = 0x7F,
    TC_FOLLOWER_SETPOINT = 0x10, TC_HOLD = 0x11, TC_HOME_START = 0x12, TC_HOMING_STATUS = 0x13,
    TC_FOLLOWER_STATE = 0x14, TC_DRIVE_CONFIG = 0x15,
    TC_MASTER_TORQUE = 0x20, TC_MASTER_STATE = 0x21, TC_AXIS_CONFIG = 0x22
};

/* Error report codes */
enum {
    TC_E_BAD_CRC = 1, TC_E_BAD_FRAME = 2, TC_E_UNKNOWN_TYPE = 3, TC_E_BAD_LENGTH = 4, TC_E_OUT_OF_RANGE = 5,
    TC_E_BAD_VERSION = 6, TC_E_NOT_HOMED = 7, TC_E_BUSY = 8
};

/* why the stream decoder threw a frame away */
typedef enum { TC_FRAME_COBS = 0, TC_FRAME_SHORT, TC_FRAME_CRC, TC_FRAME_VERSION, TC_FRAME_OVERSIZE, TC_FRAME_ERRORS } tc_frame_error;

typedef struct {
    uint8_t type;
    uint16_t seq;
    uint8_t flags;
    uint8_t payload[TC_MAX_PAYLOAD];
    size_t payload_len;
} tc_frame;

/* One field value: integers in .i, float32 in .f (the layout says which). */
typedef union {
    int64_t i;
    float f;
} tc_value;

typedef struct {
    tc_value values[TC_MAX_FIELDS];
    size_t n_values;
    uint8_t tail[TC_MAX_TAIL]; /* Ping/Pong data */
    size_t tail_len;
} tc_message;

typedef struct {
    uint8_t buf[TC_MAX_ENCODED];
    size_t len;
    int skipping; /* an oversize frame: drop bytes until the next delimiter */
    uint32_t frames;
    uint32_t errors[TC_FRAME_ERRORS];
    uint32_t resyncs;
} tc_decoder;

uint16_t tc_crc16(const uint8_t *data, size_t n);
size_t tc_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* returns the decoded length, or (size_t)-1 for invalid COBS */
size_t tc_cobs_decode(const uint8_t *in, size_t n, uint8_t *out);

/* One frame's bytes with the delimiter into out (at least TC_MAX_ENCODED + 1 bytes); 0 if the payload is too long. */
size_t tc_encode_frame(uint8_t type, uint16_t seq, uint8_t flags, const uint8_t *payload, size_t n, uint8_t *out);

void tc_decoder_init(tc_decoder *d);
/* Feed one byte: 1 when *out holds a new frame, 0 when none is complete, -1 - tc_frame_error when one was thrown away. */
int tc_decoder_feed(tc_decoder *d, uint8_t byte, tc_frame *out);

/* The layout of a message type ("I" u32, "H" u16, "B" u8, "i" i32, "h" i16, "f" f32, "*" a byte tail), or NULL. */
const char *tc_layout(uint8_t type);
/* Payload -> values: 0 ok, TC_E_UNKNOWN_TYPE or TC_E_BAD_LENGTH. */
int tc_unpack(uint8_t type, const uint8_t *payload, size_t n, tc_message *m);
/* Values -> payload: its length, or 0 for an unknown type (a message without fields has length 0 too: check tc_layout). */
size_t tc_pack(uint8_t type, const tc_message *m, uint8_t *payload);

/* Dispatch skeleton: the board's handler for each decoded message; it may write replies through send. */
typedef void (*tc_send_fn)(void *ctx, const uint8_t *bytes, size_t n);
typedef struct {
    tc_decoder decoder;
    uint16_t seq; /* this side's frame counter */
    tc_send_fn send;
    void *ctx;
    /* returns 0, or an Error code to report (detail in *detail) */
    int (*on_message)(void *ctx, const tc_frame *frame, const tc_message *m, uint8_t *detail);
} tc_endpoint;

void tc_endpoint_init(tc_endpoint *e, tc_send_fn send, int (*on_message)(void *, const tc_frame *, const tc_message *, uint8_t *),
                      void *ctx);
/* Feed received bytes: frames are decoded and dispatched; bad ones answered with Error reports. */
void tc_endpoint_receive(tc_endpoint *e, const uint8_t *bytes, size_t n);
/* Send one message (flags: TC_FLAG_RESPONSE for answers); returns the seq used. */
uint16_t tc_endpoint_send(tc_endpoint *e, uint8_t type, uint8_t flags, const tc_message *m);
void tc_endpoint_send_error(tc_endpoint *e, uint16_t request_seq, uint8_t code, uint8_t offending_type, uint8_t detail);

#ifdef __cplusplus
}
#endif
#endif
