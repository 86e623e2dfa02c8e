"""The framed serial protocol between a site and its board (docs/serial.md).

``framing``: COBS frames with a 0x00 delimiter, a header {version, type, seq, flags} and a
CRC-16/CCITT-FALSE; the stream decoder that resynchronizes at the next delimiter.
``messages``: the little-endian fixed-layout payloads. ``budget``: bytes per frame against the
baud rate. ``vectors``: the shared test vectors (vectors.toml). These four are pure.
``port``: the pyserial link (reader thread, reconnect, counters); ``pty_board``: a board
emulator's side of a pseudo-terminal, with fault injection.
"""
