/* The few Arduino API calls the follower sketch makes, as host stand-ins: enough for the host's C++
 * compiler to check the sketch against the core (tests/serial/test_firmware.py), not to run it.
 * The Arduino IDE includes its own Arduino.h in every sketch, as -include does here. */
#pragma once
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include <algorithm>
using std::min;

#define INPUT_PULLUP 2

struct UsbSerial {
  void begin(unsigned long) {}
  size_t write(const uint8_t *, size_t n) { return n; }
  int available() { return 0; }
  size_t readBytes(uint8_t *, size_t) { return 0; }
};
static UsbSerial SerialUSB;

static inline uint32_t micros() { return 0; }
static inline int digitalRead(int) { return 1; }
static inline void pinMode(int, int) {}
