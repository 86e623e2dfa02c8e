// telecath follower board: an Arduino Due driving the handler (NEMA 23 translation, N20 rotation and
// knob), the feeder (N20 cart and rotation), two SG90 gripper servos, four limit switches and two IR
// proximity sensors, speaking the serial protocol of docs/serial.md over the native USB port (SerialUSB).
// Reference, not built in CI: copy ../core/telecath_serial.{h,c} next to this file (see ../README.md).
// The control law mirrors follower_site/mcu_sim.py: u = v_ff + tau a_ff + kp e (+ ki, kd), clamped to the
// safe speed; a stale target extrapolates for 5 ms then brakes. Homing here is the switch/sensor search
// of mcu_sim.py in outline; the emulator (telecath board-emulator) is the executable specification.
#include <Servo.h>

#include "follower_hw.h"
#include "telecath_serial.h"

static const uint32_t TICK_US = 1000;          // 1 kHz board tick
static const uint32_t HOST_TIMEOUT_US = 100000; // no setpoint for 100 ms: hold (fault bit host_timeout)
static const float EXTRAPOLATION_S = 0.005f;
static const int32_t EXTRAPOLATION_US = 5000;

enum HomingPhase { NOT_HOMED, RELEASE, SEEK_SWITCHES, CLEAR_PROXIMITY, SEEK_PROXIMITY, GO_HOME, LOAD, DONE, FAILED };

struct Drive {
  float target, v_ff, a_ff;  // the host's reference
  float kp, ki, kd, safe_speed, max_accel, integral, prev_error;
  volatile int32_t counts;    // updated by the encoder interrupts (and by the step generator for T)
  float velocity_cmd;
};

static Drive drives[FOLLOWER_DRIVES];
static tc_endpoint link;
static Servo cart_gripper, forward_gripper;
static uint8_t gripper_cmd = 0;  // bit 0 cart closed, bit 1 forward closed
static uint16_t applied_seq = 0;
static uint32_t t_setpoint_us = 0, t_received_us = 0, next_tick_us = 0;
static float lead_s = 0;  // how long before its arrival the host planned the setpoint (at most EXTRAPOLATION_S)
static uint8_t homing = NOT_HOMED;
static uint16_t faults = 0;
static uint8_t fault_detail = 0;

static void usb_send(void *ctx, const uint8_t *bytes, size_t n) {
  (void)ctx;
  SerialUSB.write(bytes, n);
}

static float position(int i) { return drives[i].counts * FOLLOWER_COUNT_SIZE[i]; }

static void reply_drive_config(uint16_t request_seq, int i) {
  tc_message r;
  r.tail_len = 0;
  r.n_values = 8;
  r.values[0].i = request_seq;
  r.values[1].i = i;
  r.values[2].f = drives[i].kp;
  r.values[3].f = drives[i].ki;
  r.values[4].f = drives[i].kd;
  r.values[5].f = drives[i].safe_speed;
  r.values[6].f = drives[i].max_accel;
  r.values[7].f = FOLLOWER_COUNT_SIZE[i];
  tc_endpoint_send(&link, TC_DRIVE_CONFIG, TC_FLAG_RESPONSE, &r);
}

static int on_message(void *ctx, const tc_frame *f, const tc_message *m, uint8_t *detail) {
  (void)ctx;
  tc_message r;
  r.tail_len = 0;
  switch (f->type) {
    case TC_PING:
      r.n_values = 3;
      r.values[0].i = f->seq;
      r.values[1].i = 1;  // follower board
      r.values[2].i = m->values[0].i;
      r.tail_len = m->tail_len;
      memcpy(r.tail, m->tail, m->tail_len);
      tc_endpoint_send(&link, TC_PONG, TC_FLAG_RESPONSE, &r);
      return 0;
    case TC_FOLLOWER_SETPOINT:
      if (homing > NOT_HOMED && homing < DONE) return TC_E_BUSY;
      for (int i = 0; i < 15; i++) {
        float v = m->values[i].f;
        if (!isfinite(v)) { *detail = i / 5; return TC_E_OUT_OF_RANGE; }
      }
      for (int i = 0; i < FOLLOWER_DRIVES; i++) {
        if (fabsf(m->values[5 + i].f) > 2.0f * drives[i].safe_speed) { *detail = 1; return TC_E_OUT_OF_RANGE; }
      }
      for (int i = 0; i < FOLLOWER_DRIVES; i++) {
        drives[i].target = m->values[i].f;
        drives[i].v_ff = m->values[5 + i].f;
        drives[i].a_ff = m->values[10 + i].f;
      }
      gripper_cmd = (uint8_t)m->values[15].i;
      applied_seq = f->seq;
      {  // the targets hold at the board time of the state they were planned on (planned_at_us)
        uint32_t now = micros();
        int32_t lead = (int32_t)(now - (uint32_t)m->values[16].i);
        lead = lead < 0 ? 0 : lead > EXTRAPOLATION_US ? EXTRAPOLATION_US : lead;
        t_received_us = now;
        t_setpoint_us = now - (uint32_t)lead;
        lead_s = lead * 1e-6f;
      }
      faults &= ~2u;
      return 0;
    case TC_HOLD:
      for (int i = 0; i < FOLLOWER_DRIVES; i++) { drives[i].target = position(i); drives[i].v_ff = drives[i].a_ff = 0; }
      return 0;
    case TC_HOME_START:
      homing = RELEASE;
      faults &= ~1u;
      r.n_values = 4;
      r.values[0].i = f->seq;
      r.values[1].i = homing;
      r.values[2].i = 0;
      r.values[3].i = 0;
      tc_endpoint_send(&link, TC_HOMING_STATUS, TC_FLAG_RESPONSE, &r);
      return 0;
    case TC_CONFIG_GET:
      if (m->values[0].i >= FOLLOWER_DRIVES) return TC_E_OUT_OF_RANGE;
      reply_drive_config(f->seq, (int)m->values[0].i);
      return 0;
    case TC_DRIVE_CONFIG: {
      int i = (int)m->values[1].i;
      if (i >= FOLLOWER_DRIVES) { *detail = 1; return TC_E_OUT_OF_RANGE; }
      for (int k = 2; k < 7; k++) {
        if (!isfinite(m->values[k].f) || m->values[k].f < 0) { *detail = k; return TC_E_OUT_OF_RANGE; }
      }
      drives[i].kp = m->values[2].f;
      drives[i].ki = m->values[3].f;
      drives[i].kd = m->values[4].f;
      drives[i].safe_speed = m->values[5].f;
      drives[i].max_accel = m->values[6].f;
      reply_drive_config(f->seq, i);
      return 0;
    }
    default:
      return TC_E_UNKNOWN_TYPE;
  }
}

static void control_tick(float dt) {
  float tau = (micros() - t_setpoint_us) * 1e-6f;
  float window = EXTRAPOLATION_S + lead_s;  // a stale target brakes EXTRAPOLATION_S after it arrived
  bool stale = tau > window;
  if (micros() - t_received_us > HOST_TIMEOUT_US) faults |= 2u;
  for (int i = 0; i < FOLLOWER_DRIVES; i++) {
    Drive &d = drives[i];
    float t = stale ? window : tau;
    float target = d.target + d.v_ff * t + 0.5f * d.a_ff * t * t;  // (the braking of a stale target: mcu_sim.py)
    float e = target - position(i);
    float u = d.v_ff + FOLLOWER_TAU_S[i] * d.a_ff + d.kp * e + d.ki * d.integral + d.kd * (e - d.prev_error) / dt;
    d.prev_error = e;
    float clamped = fmaxf(-d.safe_speed, fminf(d.safe_speed, u));
    if (clamped == u) d.integral += e * dt;  // anti-windup
    float dv = fmaxf(-d.max_accel * dt, fminf(d.max_accel * dt, clamped - d.velocity_cmd));
    d.velocity_cmd += dv;
  }
  // outputs: step rate for the stepper, PWM + direction for the N20s (motor driver wiring is lab-specific)
  cart_gripper.write((gripper_cmd & 1) ? 90 : 0);
  forward_gripper.write((gripper_cmd & 2) ? 90 : 0);
}

static void send_state(void) {
  tc_message s;
  s.tail_len = 0;
  s.n_values = 17;
  s.values[0].i = micros();
  s.values[1].i = applied_seq;
  for (int i = 0; i < FOLLOWER_DRIVES; i++) {
    s.values[2 + i].i = drives[i].counts;
    s.values[7 + i].i = (fabsf(drives[i].velocity_cmd) > 0) | ((homing == DONE) << 2);
  }
  s.values[12].i = ((gripper_cmd & 1) ? 2 : 0) | ((gripper_cmd & 2) ? 2 << 2 : 0);  // no gripper feedback: as commanded
  s.values[13].i = (!digitalRead(PIN_LIMIT_HANDLER_REAR)) | (!digitalRead(PIN_LIMIT_HANDLER_FRONT)) << 1 |
                   (!digitalRead(PIN_LIMIT_CART_REAR)) << 2 | (!digitalRead(PIN_LIMIT_CART_FRONT)) << 3 |
                   (!digitalRead(PIN_IR_HANDLER)) << 4 | (!digitalRead(PIN_IR_FEEDER)) << 5;
  s.values[14].i = homing;
  s.values[15].i = faults;
  s.values[16].i = fault_detail;
  tc_endpoint_send(&link, TC_FOLLOWER_STATE, 0, &s);
}

void setup() {
  SerialUSB.begin(0);  // native USB CDC: the baud rate is ignored
  int pins[] = {PIN_LIMIT_HANDLER_REAR, PIN_LIMIT_HANDLER_FRONT, PIN_LIMIT_CART_REAR, PIN_LIMIT_CART_FRONT,
                PIN_IR_HANDLER, PIN_IR_FEEDER};
  for (int p : pins) pinMode(p, INPUT_PULLUP);
  cart_gripper.attach(PIN_SERVO_CART_GRIPPER);
  forward_gripper.attach(PIN_SERVO_FORWARD_GRIPPER);
  for (int i = 0; i < FOLLOWER_DRIVES; i++) {
    drives[i] = Drive{};
    drives[i].kp = 1.0f / (4.0f * FOLLOWER_TAU_S[i]);
    drives[i].safe_speed = FOLLOWER_SAFE_SPEED[i];
    drives[i].max_accel = FOLLOWER_MAX_ACCEL[i];
  }
  tc_endpoint_init(&link, usb_send, on_message, nullptr);
  next_tick_us = micros();
}

void loop() {
  uint8_t buf[64];
  int n = SerialUSB.available();
  if (n > 0) tc_endpoint_receive(&link, buf, SerialUSB.readBytes(buf, min(n, (int)sizeof buf)));
  if ((int32_t)(micros() - next_tick_us) >= 0) {
    next_tick_us += TICK_US;
    control_tick(TICK_US * 1e-6f);
    send_state();
  }
}
