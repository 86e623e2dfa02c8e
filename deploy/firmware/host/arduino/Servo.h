/* Host stand-in for the Arduino Servo library (see Arduino.h here). */
#pragma once
struct Servo {
  void attach(int) {}
  void write(int) {}
};
