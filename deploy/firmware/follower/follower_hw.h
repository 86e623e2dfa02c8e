/* The follower board's hardware as documented constants (the paper's tab:motors, Follower
 * prototype; assumptions as in follower_site/drives.py). Drive order: handler T, handler R,
 * handler B (knob), cart T, feeder R. count size = joint units per encoder count (or microstep). */
#ifndef FOLLOWER_HW_H
#define FOLLOWER_HW_H

#define FOLLOWER_DRIVES 5
#define N20_PULSES_PER_REV 28.0f
#define PI_F 3.14159265358979f

/* joint travel per gearbox-output revolution, and counts per output revolution */
#define HANDLER_T_MM_PER_REV 5.0f                     /* SFU1605 ball screw lead (assumed) */
#define HANDLER_T_COUNTS_PER_REV (200.0f * 16.0f)     /* NEMA 23, 1/16 microstepping, open loop */
#define HANDLER_R_DEG_PER_REV (360.0f * 4.0f / 21.0f) /* chain stage after the N20 380:1 */
#define HANDLER_R_COUNTS_PER_REV (N20_PULSES_PER_REV * 380.0f)
#define HANDLER_B_DEG_PER_REV 360.0f                  /* N20 1000:1 on the knob */
#define HANDLER_B_COUNTS_PER_REV (N20_PULSES_PER_REV * 1000.0f)
#define CART_T_MM_PER_REV (PI_F * 0.5f * 22.0f)       /* 22-tooth module 0.5 pinion on the rack */
#define CART_T_COUNTS_PER_REV (N20_PULSES_PER_REV * 210.0f)
#define FEEDER_R_DEG_PER_REV 90.0f                    /* 1:4 stage after the N20 298:1 */
#define FEEDER_R_COUNTS_PER_REV (N20_PULSES_PER_REV * 298.0f)

static const float FOLLOWER_COUNT_SIZE[FOLLOWER_DRIVES] = {
    HANDLER_T_MM_PER_REV / HANDLER_T_COUNTS_PER_REV, HANDLER_R_DEG_PER_REV / HANDLER_R_COUNTS_PER_REV,
    HANDLER_B_DEG_PER_REV / HANDLER_B_COUNTS_PER_REV, CART_T_MM_PER_REV / CART_T_COUNTS_PER_REV,
    FEEDER_R_DEG_PER_REV / FEEDER_R_COUNTS_PER_REV};
/* velocity clamp (units/s), acceleration limit (units/s^2), motor lag tau (s): kp = 1 / (4 tau) */
static const float FOLLOWER_SAFE_SPEED[FOLLOWER_DRIVES] = {40.0f, 55.3714f, 112.2f, 48.9565f, 93.075f};
static const float FOLLOWER_MAX_ACCEL[FOLLOWER_DRIVES] = {2000.0f, 5000.0f, 5000.0f, 5000.0f, 5000.0f};
static const float FOLLOWER_TAU_S[FOLLOWER_DRIVES] = {0.001f, 0.008f, 0.01f, 0.008f, 0.008f};

/* Arduino Due pins (the prototype's wiring; adjust to yours) */
#define PIN_HANDLER_T_STEP 2
#define PIN_HANDLER_T_DIR 3
#define PIN_LIMIT_HANDLER_REAR 22
#define PIN_LIMIT_HANDLER_FRONT 23
#define PIN_LIMIT_CART_REAR 24
#define PIN_LIMIT_CART_FRONT 25
#define PIN_IR_HANDLER 26
#define PIN_IR_FEEDER 27
#define PIN_SERVO_CART_GRIPPER 8
#define PIN_SERVO_FORWARD_GRIPPER 9

#endif
