/* fw_sup.c -- the supervisor and the fault registry (C port of
 * firmware/supervisor.py and firmware/faults.py FaultRegistry).
 *
 * States INIT / ARMED / RUNNING / FAULT; operator commands; the start
 * interlock's go_running; the timed checks of poll(now_us) (sensor timeout,
 * amplifier heartbeat timeout) and auto start.  Time stamps are wrapped
 * int32 us; differences are fw_sub_wrap (WRAP).  Counters (rejected,
 * latch counts) saturate at INT32_MAX; transitions wraps modulo 2**32 (the
 * Python int does not, after 2**31 transitions: never reached).
 */
#include "fw_isr.h"
#include "fw_fixed.h"

#define NMT_BOOTUP 0
#define NMT_STOPPED 4

void fw_faults_clear(struct fw_faults *f)
{
    int32_t i;
    f->flags = 0;
    for (i = 0; i < FW_N_FAULTS; i++) {
        f->first_k[i] = -1;
        f->first_us[i] = 0;
    }
}

static void faults_latch(struct fw_faults *f, int32_t bit, int32_t k, int32_t t_us)
{
    uint32_t m = 1u << bit;
    if (!(f->flags & m)) {
        f->flags |= m;
        f->first_k[bit] = k;
        f->first_us[bit] = t_us;
        if (f->count[bit] < INT32_MAX)
            f->count[bit]++;
    }
}

static void transition(struct fw_sup *s)
{
    s->transitions = fw_add_wrap(s->transitions, 1);
}

/* Set a sticky flag; from ARMED or RUNNING go to FAULT. */
void fw_sup_latch(struct fw_isr *isr, int32_t bit, int32_t k, int32_t now_us)
{
    struct fw_sup *s = &isr->sup;
    faults_latch(&isr->faults, bit, k, now_us);
    if (s->state == FW_ARMED || s->state == FW_RUNNING) {
        s->state = FW_FAULT;
        s->start_pending = 0;
        transition(s);
    }
}

/* What keeps the controller from arming at now_us (FW_ARM_OK: nothing), in
 * supervisor.py's order: image, fault flags, amplifier heartbeat (none, too
 * old, Stopped), no accepted ServoPosition at most pos_max_age_us old, the
 * amplifier's alarm (last valid ServoStatus: Fault or QuickStopActive). */
int32_t fw_sup_arm_blocker(const struct fw_isr *isr, int32_t now_us)
{
    const struct fw_sup *s = &isr->sup;
    if (!s->image_ok)
        return FW_ARM_BAD_IMAGE;
    if (isr->faults.flags != 0)
        return FW_ARM_FAULTS;
    if (!s->hb_seen || fw_sub_wrap(now_us, s->hb_last_us) > s->hb_timeout_us || s->hb_nmt == NMT_STOPPED)
        return FW_ARM_HEARTBEAT;
    if (!s->pos_seen || fw_sub_wrap(now_us, s->pos_last_us) > s->pos_max_age_us)
        return FW_ARM_SERVO_POSITION;
    if (s->servo_alarm)
        return FW_ARM_SERVO_ALARM;
    return FW_ARM_OK;
}

int32_t fw_sup_can_arm(const struct fw_isr *isr, int32_t now_us)
{
    return fw_sup_arm_blocker(isr, now_us) == FW_ARM_OK;
}

/* A refused Arm or re-arm, counted by its reason (saturating). */
static void refuse_arm(struct fw_isr *isr, int32_t now_us)
{
    int32_t why = fw_sup_arm_blocker(isr, now_us);
    if (isr->sup.arm_refused[why] < INT32_MAX)
        isr->sup.arm_refused[why]++;
}

/* An unconfirmed ServoPosition: arming waits for a confirmed one. */
void fw_sup_withdraw_servo_position(struct fw_isr *isr)
{
    isr->sup.pos_seen = 0;
}

/* A ServoPosition passed the ISR's checks and was confirmed at now_us. */
void fw_sup_on_servo_position(struct fw_isr *isr, int32_t now_us)
{
    isr->sup.pos_seen = 1;
    isr->sup.pos_last_us = now_us;
}

/* AmplifierHeartbeat: BootUp or Stopped while ARMED/RUNNING is a fault. */
void fw_sup_on_servo_heartbeat(struct fw_isr *isr, int32_t nmt, int32_t now_us)
{
    struct fw_sup *s = &isr->sup;
    s->hb_seen = 1;
    s->hb_last_us = now_us;
    s->hb_nmt = nmt;
    if ((nmt == NMT_BOOTUP || nmt == NMT_STOPPED) && (s->state == FW_ARMED || s->state == FW_RUNNING))
        fw_sup_latch(isr, FW_F_SERVO_HEARTBEAT, s->last_k, now_us);
}

/* A ServoStatus that passed its E2E check. */
void fw_sup_on_servo_status(struct fw_isr *isr, int32_t ready, int32_t fault, int32_t fault_code, int32_t now_us,
                            int32_t enabled, int32_t quick_stop)
{
    struct fw_sup *s = &isr->sup;
    int32_t st;
    s->servo_ready = ready ? 1 : 0;
    s->servo_alarm = (fault || quick_stop) ? 1 : 0;
    if (fault) {
        s->servo_fault_code = fault_code;
        fw_sup_latch(isr, FW_F_SERVO_FAULT, s->last_k, now_us);
        return;
    }
    st = s->state;
    if (st == FW_ARMED || st == FW_RUNNING) {
        if (enabled && !quick_stop)
            s->servo_enabled_seen = 1;
        else if (s->servo_enabled_seen)
            fw_sup_latch(isr, FW_F_SERVO_FAULT, s->last_k, now_us);
    }
}

static void arm(struct fw_isr *isr, int32_t now_us)
{
    struct fw_sup *s = &isr->sup;
    s->state = FW_ARMED;
    s->servo_enabled_seen = 0;
    if (!s->sensor_seen) {
        s->sensor_seen = 1;
        s->sensor_last_us = now_us;
    }
}

/* An OperatorCommand that passed its E2E check; 1 accepted, 0 rejected. */
int32_t fw_sup_on_operator(struct fw_isr *isr, int32_t cmd, int32_t mode, int32_t now_us)
{
    struct fw_sup *s = &isr->sup;
    int32_t st = s->state;
    if (cmd == FW_CMD_START && st == FW_ARMED) {
        s->start_pending = 1;
        return 1;
    } else if (cmd == FW_CMD_STOP && st == FW_RUNNING) {
        s->state = FW_ARMED;
    } else if (cmd == FW_CMD_STOP && st == FW_ARMED && s->start_pending) {
        s->start_pending = 0;
        return 1;
    } else if (cmd == FW_CMD_STOP && st == FW_ARMED) {
        fw_sup_latch(isr, FW_F_OPERATOR_STOP, s->last_k, now_us);
        return 1;
    } else if (cmd == FW_CMD_ARM && st == FW_INIT && fw_sup_can_arm(isr, now_us)) {
        arm(isr, now_us);
    } else if (cmd == FW_CMD_ARM && st == FW_INIT) {
        refuse_arm(isr, now_us);
        if (s->rejected < INT32_MAX)
            s->rejected++;
        return 0;
    } else if (cmd == FW_CMD_RESET && (st == FW_FAULT || st == FW_INIT)) {
        fw_faults_clear(&isr->faults);
        if (!s->image_ok)
            faults_latch(&isr->faults, FW_F_BAD_IMAGE, -1, now_us);
        if (st == FW_FAULT && fw_sup_can_arm(isr, now_us)) {
            arm(isr, now_us);
        } else {
            if (st == FW_FAULT)
                refuse_arm(isr, now_us);
            s->state = FW_INIT;
        }
    } else if (cmd == FW_CMD_SETMODE && 0 <= mode && mode <= 4) {
        s->mode_request = mode;
        return 1;
    } else if (cmd == FW_CMD_NONE) {
        return 1;
    } else {
        if (s->rejected < INT32_MAX)
            s->rejected++;
        return 0;
    }
    transition(s);
    return 1;
}

/* The start interlock is met (the ISR decides): close the loop. */
void fw_sup_go_running(struct fw_isr *isr)
{
    struct fw_sup *s = &isr->sup;
    if (s->state == FW_ARMED && s->start_pending) {
        s->state = FW_RUNNING;
        s->start_pending = 0;
        transition(s);
    }
}

/* min(pulses x measured period, max), or max before a period was measured;
 * the product in int64 (no overflow). */
int32_t fw_sup_sensor_timeout_us(const struct fw_isr *isr)
{
    const struct fw_sup *s = &isr->sup;
    int64_t lim = s->timeout_max_us;
    int32_t p = s->period_us;
    if (p > 0) {
        int64_t t = (int64_t)s->timeout_pulses * p;
        if (t < lim)
            lim = t;
    }
    return (int32_t)lim;
}

/* Timed supervision and auto start; between frames. */
void fw_sup_poll(struct fw_isr *isr, int32_t now_us)
{
    struct fw_sup *s = &isr->sup;
    int32_t st = s->state;
    if (st == FW_ARMED || st == FW_RUNNING) {
        if (s->sensor_seen && fw_sub_wrap(now_us, s->sensor_last_us) > fw_sup_sensor_timeout_us(isr))
            fw_sup_latch(isr, FW_F_SENSOR_TIMEOUT, s->last_k, now_us);
        if (s->hb_seen && fw_sub_wrap(now_us, s->hb_last_us) > s->hb_timeout_us)
            fw_sup_latch(isr, FW_F_SERVO_HEARTBEAT, s->last_k, now_us);
    }
    if (s->auto_pending) {
        if (s->state == FW_INIT && fw_sup_can_arm(isr, now_us)) {
            arm(isr, now_us);
            transition(s);
        }
        if (s->state == FW_ARMED) {
            s->start_pending = 1;
            s->auto_pending = 0;
        }
    }
}
