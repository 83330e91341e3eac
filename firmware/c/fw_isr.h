/* fw_isr.h -- THE CONTRACT of the C controller: the per-frame firmware path
 * of firmware/isr.py (with firmware/pid.py, the supervisor of
 * firmware/supervisor.py, the fault registry of firmware/faults.py and the
 * lean E2E check / protect of bus/e2e.py) as C99.
 *
 * A replacement implementation provides these types (same field names,
 * any order: the binding reads the layout tables below) and these functions;
 * firmware/c_isr.py then runs it in the node and the SIL checks compare it
 * with the Python firmware field for field.
 *
 * Memory: the caller owns every object (a static instance on the target, a
 * buffer of fw_sizeof() bytes on the host); nothing is allocated.  The table
 * image is read in place (flash): the controller keeps a pointer to it.
 * Integers only (int32_t values in the Q formats of fw_fixed.h, int64_t
 * intermediates); no floating point anywhere in this code.
 *
 * Layout tables: every struct's fields are listed once, in an X-macro
 * (FW_*_FIELDS); the struct is declared from it and fw_layout() returns
 * name, offset and size of every field, so the Python binding maps the
 * state without a hand-copied layout.
 */
#ifndef FW_ISR_H
#define FW_ISR_H

#include <stddef.h>
#include <stdint.h>

#define FW_API_VERSION 1
#define FW_N_FAULTS 11          /* firmware/faults.py FAULTS */
#define FW_N_MODES 5            /* open_loop p pd pid piecewise */
#define FW_MAX_SEGMENTS 32      /* config.py: pid.segments max_len */
#define FW_SEG_TABLE 16384      /* CrankCount is 14 bits: k < 16384 */
#define FW_N_E2E 6              /* bus.e2e statuses */
#define FW_RECORD_FIELDS 20     /* firmware/telemetry.py FIELDS */
#define FW_N_ARM_BLOCKERS 6     /* supervisor.py ARM_BLOCKERS */
#define FW_APPROACH_CAP (1 << 24) /* isr.py APPROACH_CAP, cu */
#define FW_RESYNC_FRAMES 8      /* isr.py RESYNC_FRAMES: failing frames that re-reference the crank count */

/* states, modes, commands, E2E statuses, fault bits (the Python values) */
enum { FW_INIT = 0, FW_ARMED = 1, FW_RUNNING = 2, FW_FAULT = 3 };
enum { FW_MODE_OPEN = 0, FW_MODE_P = 1, FW_MODE_PD = 2, FW_MODE_PID = 3, FW_MODE_PIECEWISE = 4 };
enum { FW_CMD_NONE = 0, FW_CMD_START = 1, FW_CMD_STOP = 2, FW_CMD_RESET = 3, FW_CMD_SETMODE = 4, FW_CMD_ARM = 5 };
enum { FW_E2E_OK = 0, FW_E2E_OK_SOME_LOST = 1, FW_E2E_REPEATED = 2, FW_E2E_NO_NEW_DATA = 3,
       FW_E2E_WRONG_SEQUENCE = 4, FW_E2E_CRC_ERROR = 5 };
enum { FW_F_SENSOR_TIMEOUT = 0, FW_F_E2E = 1, FW_F_ENCODER_JUMP = 2, FW_F_FOLLOWING_ERROR = 3,
       FW_F_SOFT_LIMIT = 4, FW_F_SERVO_HEARTBEAT = 5, FW_F_SERVO_FAULT = 6, FW_F_BAD_IMAGE = 7,
       FW_F_COMMAND_SPOOF = 8, FW_F_SENSOR_PLAUSIBILITY = 9, FW_F_OPERATOR_STOP = 10 };

/* why arming is refused (supervisor.py ARM_*), in the order checked */
enum { FW_ARM_OK = 0, FW_ARM_BAD_IMAGE = 1, FW_ARM_FAULTS = 2, FW_ARM_HEARTBEAT = 3, FW_ARM_SERVO_POSITION = 4,
       FW_ARM_SERVO_ALARM = 5 };
/* fw_on_servo_position results (isr.py POS_*) */
enum { FW_POS_OK = 0, FW_POS_RANGE = 1, FW_POS_DISAGREE = 2, FW_POS_UNCONFIRMED = 3 };

/* image load results (fw_image_check): 0 ok, else the check that failed,
 * in table_image.py's order */
enum { FW_IMG_OK = 0, FW_IMG_SHORT = 1, FW_IMG_CRC = 2, FW_IMG_MAGIC = 3, FW_IMG_VERSION = 4,
       FW_IMG_HEADER = 5, FW_IMG_SIZE = 6, FW_IMG_QFORMAT = 7, FW_IMG_INDEX = 8, FW_IMG_LIMITS = 9 };

#define FW_DECLARE(type, name, dim) type name dim;

/* One gain segment: Q16 gains, Q0 epsilon (config.py Gains). */
#define FW_GAINS_FIELDS(X) \
    X(int32_t, from_count, ) X(int32_t, kp, ) X(int32_t, ki, ) X(int32_t, kd, ) X(int32_t, eps, )
struct fw_gains { FW_GAINS_FIELDS(FW_DECLARE) };

/* Everything the ISR, PID and supervisor read, as ints (ControllerParams,
 * plus the E2E data ids of the DBC).  Filled by the caller from the same
 * ControllerParams the Python firmware uses. */
#define FW_PARAMS_FIELDS(X) \
    X(int32_t, mode, ) X(int32_t, auto_start, ) X(int32_t, armed_hold, ) X(int32_t, safe_quick_stop, ) \
    X(int32_t, safe_retract, ) X(int32_t, output_shift, ) X(int32_t, pid_always, ) \
    X(struct fw_gains, fixed, ) X(int32_t, n_segments, ) X(struct fw_gains, segments, [FW_MAX_SEGMENTS]) \
    X(int32_t, u_limit, ) X(int32_t, du_limit, ) X(int32_t, slider_rate_cu, ) X(int32_t, timeout_pulses, ) \
    X(int32_t, timeout_max_us, ) X(int32_t, e2e_window, ) X(int32_t, e2e_max_errors, ) \
    X(int32_t, e2e_max_delta, ) X(int32_t, jump_counts, ) X(int32_t, ferr_limit, ) X(int32_t, ferr_time_us, ) \
    X(int32_t, servo_hb_timeout_us, ) X(int32_t, servo_pos_window_cu, ) X(int32_t, servo_pos_max_age_us, ) \
    X(int32_t, servo_pos_still_cu, ) \
    X(int32_t, engage_bleed, ) X(int32_t, fade_limit, ) X(int32_t, corr_filter, ) X(int32_t, ff_lead, ) \
    X(int32_t, stop_decel, ) X(int32_t, stop_margin_cu, ) \
    X(int32_t, catch_accel, ) X(int32_t, catch_speed, ) \
    X(int32_t, sensor_data_id, ) X(int32_t, command_data_id, )
struct fw_params { FW_PARAMS_FIELDS(FW_DECLARE) };

/* The fault registry (faults.py FaultRegistry). */
#define FW_FAULTS_FIELDS(X) \
    X(uint32_t, flags, ) X(int32_t, first_k, [FW_N_FAULTS]) X(int32_t, first_us, [FW_N_FAULTS]) \
    X(int32_t, count, [FW_N_FAULTS])
struct fw_faults { FW_FAULTS_FIELDS(FW_DECLARE) };

/* The supervisor (supervisor.py Supervisor); booleans are 0/1. */
#define FW_SUP_FIELDS(X) \
    X(int32_t, state, ) X(int32_t, image_ok, ) X(int32_t, auto_pending, ) X(int32_t, start_pending, ) \
    X(int32_t, mode_request, ) X(int32_t, hb_seen, ) X(int32_t, hb_last_us, ) X(int32_t, hb_nmt, ) \
    X(int32_t, hb_timeout_us, ) X(int32_t, pos_seen, ) X(int32_t, pos_last_us, ) X(int32_t, pos_max_age_us, ) \
    X(int32_t, servo_fault_code, ) X(int32_t, servo_ready, ) X(int32_t, servo_alarm, ) \
    X(int32_t, servo_enabled_seen, ) X(int32_t, timeout_pulses, ) X(int32_t, timeout_max_us, ) \
    X(int32_t, sensor_seen, ) X(int32_t, sensor_last_us, ) X(int32_t, period_us, ) X(int32_t, last_k, ) \
    X(int32_t, rejected, ) X(int32_t, transitions, ) X(int32_t, arm_refused, [FW_N_ARM_BLOCKERS])
struct fw_sup { FW_SUP_FIELDS(FW_DECLARE) };

/* The incremental PID (pid.py Pid). */
#define FW_PID_FIELDS(X) \
    X(int32_t, u_limit, ) X(int32_t, du_limit, ) X(int32_t, fade_limit, ) X(int32_t, e1, ) X(int32_t, de1, ) X(int32_t, u, ) \
    X(int32_t, p, ) X(int32_t, i, ) X(int32_t, d, ) X(int32_t, du, ) X(int32_t, flags, )
struct fw_pid { FW_PID_FIELDS(FW_DECLARE) };

/* Lean E2E receiver (bus.e2e LeanChecker); last = -1: no frame yet. */
#define FW_E2E_RX_FIELDS(X) \
    X(int32_t, data_id, ) X(int32_t, length, ) X(int32_t, max_delta, ) X(int32_t, last, ) \
    X(int32_t, expect, ) X(int32_t, no_new, ) X(int32_t, lost, ) X(int32_t, counts, [FW_N_E2E])
struct fw_e2e_rx { FW_E2E_RX_FIELDS(FW_DECLARE) };

/* E2E sender (bus.e2e Protector). */
#define FW_E2E_TX_FIELDS(X) X(int32_t, data_id, ) X(int32_t, length, ) X(int32_t, counter, )
struct fw_e2e_tx { FW_E2E_TX_FIELDS(FW_DECLARE) };

/* Telemetry ring (telemetry.py Ring): the caller's buffer of capacity
 * records of FW_RECORD_FIELDS int32 (little endian, as the Python struct). */
#define FW_RING_FIELDS(X) X(int32_t, capacity, ) X(int32_t, head, ) X(int32_t, written, )
struct fw_ring { int32_t *buf; FW_RING_FIELDS(FW_DECLARE) };

/* One parameter bank (what isr.py's Shadow swaps): the gain tables of every
 * mode, and per crank count the 4th field of isr.py's flash record: 0
 * outside the working window, 1 + the piecewise segment inside. */
struct fw_bank {
    struct fw_gains gains[FW_N_MODES][FW_MAX_SEGMENTS];
    uint8_t w[FW_SEG_TABLE];
};

/* The ISR (isr.py Isr): configuration, state, collaborators. */
#define FW_ISR_FIELDS(X) \
    X(int32_t, image_ok, ) X(int32_t, n, ) X(int32_t, smin, ) X(int32_t, smax, ) \
    X(int32_t, pid_always, ) X(int32_t, rate, ) \
    X(int32_t, shift, ) X(int32_t, jump, ) X(int32_t, ferr_limit, ) X(int32_t, ferr_time_us, ) \
    X(int32_t, stop_decel, ) X(int32_t, stop_ceil, ) X(int32_t, stop_margin, ) \
    X(uint32_t, e2e_mask, ) X(int32_t, e2e_max, ) X(int32_t, armed_hold, ) X(int32_t, quick_stop, ) \
    X(int32_t, retract, ) X(int32_t, retract_cu, ) \
    X(int32_t, mode, ) X(int32_t, seq, ) X(int32_t, k_prev, ) X(int32_t, y_prev, ) X(int32_t, ky_prev, ) \
    X(int32_t, have_prev, ) X(int32_t, up_prev, ) X(int32_t, up_valid, ) X(int32_t, loop_was_on, ) \
    X(int32_t, ext_sat, ) X(uint32_t, e2e_hist, ) X(int32_t, ferr_on, ) X(int32_t, ferr_t0, ) \
    X(int32_t, servo_actual, ) X(int32_t, servo_actual_valid, ) X(int32_t, last_e, ) \
    X(int32_t, last_arrival, ) X(int32_t, cmd_enabled, ) X(int32_t, pos_window, ) \
    X(int32_t, pos_still, ) X(int32_t, pos_candidate, ) X(int32_t, pos_candidate_valid, ) \
    X(int32_t, resync_k, ) X(int32_t, resync_y, ) X(int32_t, resync_n, ) X(int32_t, crank_resyncs, ) \
    X(int32_t, bleed, ) X(int32_t, filt, ) X(int32_t, ff_lead, ) X(int32_t, off, ) X(int64_t, cf1, ) X(int64_t, cf2, ) \
    X(int32_t, catch_accel, ) X(int32_t, catch_speed, ) X(int32_t, follow, ) X(int32_t, catch_off, ) \
    X(int32_t, catch_v, ) X(int32_t, param_swaps, ) X(int32_t, shadow_pending, ) X(int32_t, bank, ) \
    X(struct fw_sup, sup, ) X(struct fw_faults, faults, ) X(struct fw_pid, pid, ) \
    X(struct fw_e2e_rx, rx, ) X(struct fw_e2e_tx, txp, ) X(uint8_t, tx, [8])
struct fw_isr {
    const uint8_t *image;       /* the verified table image, read in place */
    struct fw_ring ring;
    FW_ISR_FIELDS(FW_DECLARE)
    struct fw_bank banks[2];    /* active: banks[bank]; shadow: banks[!bank] */
};

/* -- layout tables (for bindings) ------------------------------------------ */
struct fw_field { const char *name; int32_t offset; int32_t size; };
/* which = "isr", "sup", "faults", "pid", "rx", "txp", "params", "gains",
 * "ring": a table ending with a NULL name, or NULL for an unknown name. */
const struct fw_field *fw_layout(const char *which);
int32_t fw_sizeof(const char *which);
int32_t fw_api_version(void);

/* -- table image (table_image.py) -------------------------------------------- */
/* Verify an image blob as TableImage.from_bytes does: 0 (FW_IMG_OK) or the
 * first check that fails.  Reads only blob[0 .. len-1]. */
int32_t fw_image_check(const uint8_t *blob, int32_t len);

/* -- the controller ----------------------------------------------------------- */
/* make_controller: registry + supervisor + ISR for an image (NULL or one that
 * fails fw_image_check: BadImage, INIT forever) and parameters, writing
 * telemetry into ring_buf (ring_records records).  Returns the image check
 * result (the controller is usable either way), or -1 for parameters the
 * C controller cannot hold (more than FW_MAX_SEGMENTS segments). */
int32_t fw_init(struct fw_isr *isr, const uint8_t *image, int32_t image_len, const struct fw_params *params,
                int32_t *ring_buf, int32_t ring_records);

/* The interrupt: answer a SensorFrame payload (len bytes) arriving at now_us
 * (wrapped int32 us).  Returns the ServoCommand payload (isr->tx, 8 bytes),
 * or NULL for a payload whose length is not the DBC's: the E2E check has
 * then counted a CRC_ERROR and nothing else changed (Python raises
 * ValueError at the same point). */
const uint8_t *fw_on_sensor_frame(struct fw_isr *isr, const uint8_t *data, int32_t len, int32_t now_us);

/* FAULT safe state without a sensor frame at now_us (Isr.safe_command):
 * built by fw_command like every command. */
const uint8_t *fw_safe_command(struct fw_isr *isr, int32_t steps, int32_t now_us);

/* Build the ServoCommand in isr->tx (Isr.command, the one place a command
 * is built) and return the target it carries: an enabled target outside
 * the soft limits is clamped to the limit and latches SoftLimit (with the
 * configured QuickStop once in FAULT).  The target sent becomes up_prev. */
int32_t fw_command(struct fw_isr *isr, int32_t enable, int32_t qs, int32_t k, int32_t target, int32_t now_us);

/* A ServoPosition ActualPosition that passed the node's E2E check, at now_us
 * (Isr.on_servo_position).  Plausible: inside the soft limits and, while the
 * last command was enabled, within pos_window of its target (else
 * FW_POS_RANGE / FW_POS_DISAGREE: nothing changes).  Confirmed: commanded
 * and in agreement, or, the servo disabled, within pos_still of the
 * plausible one before; a confirmed one (FW_POS_OK) becomes the servo
 * position and the supervisor's freshness stamp, an unconfirmed one
 * (FW_POS_UNCONFIRMED) only withdraws the stamp. */
int32_t fw_on_servo_position(struct fw_isr *isr, int32_t actual_cu, int32_t now_us);

/* Switch the closed-loop mode (Isr.set_mode; loop open only). */
void fw_set_mode(struct fw_isr *isr, int32_t mode);

/* Parameter change (Isr.build_shadow + Isr.stage): build the shadow bank
 * from params (outside the interrupt) and hand it to the ISR, which swaps
 * it in at the first tick whose loop is open. -1: too many segments. */
int32_t fw_stage(struct fw_isr *isr, const struct fw_params *params);

/* FAULT retract step (Isr.retract_step). */
int32_t fw_retract_step(const struct fw_isr *isr, int32_t up, int32_t steps);

/* -- supervisor (supervisor.py) ---------------------------------------------- */
void fw_sup_latch(struct fw_isr *isr, int32_t bit, int32_t k, int32_t now_us);
int32_t fw_sup_arm_blocker(const struct fw_isr *isr, int32_t now_us);
int32_t fw_sup_can_arm(const struct fw_isr *isr, int32_t now_us);
void fw_sup_on_servo_position(struct fw_isr *isr, int32_t now_us);
void fw_sup_withdraw_servo_position(struct fw_isr *isr);
void fw_sup_on_servo_heartbeat(struct fw_isr *isr, int32_t nmt, int32_t now_us);
void fw_sup_on_servo_status(struct fw_isr *isr, int32_t ready, int32_t fault, int32_t fault_code, int32_t now_us,
                            int32_t enabled, int32_t quick_stop);
int32_t fw_sup_on_operator(struct fw_isr *isr, int32_t cmd, int32_t mode, int32_t now_us);
void fw_sup_go_running(struct fw_isr *isr);
int32_t fw_sup_sensor_timeout_us(const struct fw_isr *isr);
void fw_sup_poll(struct fw_isr *isr, int32_t now_us);
void fw_faults_clear(struct fw_faults *f);

/* -- PID (pid.py) ------------------------------------------------------------- */
/* fade_limit 0: the fade runs at du_limit (pid.py). */
void fw_pid_init(struct fw_pid *pid, int32_t u_limit, int32_t du_limit, int32_t fade_limit);
void fw_pid_start(struct fw_pid *pid, int32_t e);
int32_t fw_pid_fade(struct fw_pid *pid);
int32_t fw_pid_step(struct fw_pid *pid, int32_t e, int32_t kp, int32_t ki, int32_t kd, int32_t eps,
                    int32_t ext_sat);

/* -- E2E (bus/e2e.py) ----------------------------------------------------------- */
void fw_e2e_rx_init(struct fw_e2e_rx *rx, int32_t data_id, int32_t length, int32_t max_delta);
/* LeanChecker.check: data NULL is a missed reception (NO_NEW_DATA). */
int32_t fw_e2e_check(struct fw_e2e_rx *rx, const uint8_t *data, int32_t len);
void fw_e2e_tx_init(struct fw_e2e_tx *tx, int32_t data_id, int32_t length);
/* Protector.protect: counter nibble and CRC written into frame[0..length-1];
 * -1 (nothing written) when len is not the protected length. */
int32_t fw_e2e_protect(struct fw_e2e_tx *tx, uint8_t *frame, int32_t len);
/* CRC8 SAE-J1850 of data id (2 bytes LE) + frame[1 .. length-1]. */
uint8_t fw_e2e_crc(int32_t data_id, const uint8_t *frame, int32_t length);

/* -- fixed point, exported for the vector tests (fw_fixed.h is inline) --------- */
int64_t fw_vec_fixed(int32_t op, int64_t a, int64_t b, int32_t s);

#endif /* FW_ISR_H */
