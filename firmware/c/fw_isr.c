/* fw_isr.c -- the interrupt service routine, one call per crank pulse (C
 * port of firmware/isr.py; the steps, their order and every comparison are
 * isr.py's, which is the reference: tests/firmware/test_c_isr.py compares
 * outputs and state field for field).
 *
 * 1. SensorFrame: E2E check (fw_e2e.c), unpack with the code cantools
 *    generates from config/press.dbc (press.h, built at build time), the E2E
 *    window, plausibility (EncoderFault, k range, crank-count step, encoder
 *    jump), crank-period EMA.
 * 2. Table look-up: r(k), u_c(k), g(k) read in place from the verified
 *    image; w(k) (window / segment) from the active bank.
 * 3. e(k) = r - y (SATURATE); PID (fw_pid.c) when RUNNING in a closed mode
 *    inside the window, else fade; shadow swap and mode change at an open
 *    tick; corr = u*g / 2**(32+S), RHAZ, SATURATE; following error.
 * 4. Slider target per state: catch-up, rate limit (per crank pulse
 *    elapsed), soft limits (latch SoftLimit), safe state, retract; the start
 *    interlock;
 *    anti-windup feedback.
 * 5. ServoCommand: pack (generated code), E2E protect.
 * 6. One telemetry record of 20 int32 into the ring.
 *
 * Q formats: counts, cu, us Q0; gains and PID terms Q16; g(k) Q16.16.
 * Every intermediate that Python computes unbounded is an int64 here
 * (products, sums before a clamp); stored values are int32 (proved by the
 * clamps, as in isr.py).  Time stamps wrap (uint32 differences).
 */
#include <string.h>

#include "fw_isr.h"
#include "fw_fixed.h"
#include "press.h"

#if defined(__BYTE_ORDER__) && (__BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__)
#error "the table image and the telemetry record are little endian; this port reads them in place"
#endif

/* telemetry flags (telemetry.py) */
#define F_LOOP (1 << 5)
#define F_SLIDER_RATE (1 << 6)
#define F_SOFT_MAX (1 << 7)
#define F_SOFT_MIN (1 << 8)
#define F_USED (1 << 9)
#define F_ENABLE (1 << 10)
#define F_QUICKSTOP (1 << 11)

#define IMG_HEADER 128

static int32_t rd32(const uint8_t *p)
{
    int32_t v;
    memcpy(&v, p, 4);
    return v;
}

static uint32_t rdu32(const uint8_t *p)
{
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}

/* -- image ---------------------------------------------------------------- */

/* CRC-32 (zlib / IEEE 802.3, reflected, poly 0xEDB88320), bitwise: run once
 * at load, not in the interrupt. */
static uint32_t crc32_ieee(const uint8_t *p, uint32_t len)
{
    uint32_t c = 0xFFFFFFFFu, i;
    int32_t j;
    for (i = 0; i < len; i++) {
        c ^= p[i];
        for (j = 0; j < 8; j++)
            c = (c & 1u) ? (c >> 1) ^ 0xEDB88320u : c >> 1;
    }
    return c ^ 0xFFFFFFFFu;
}

int32_t fw_image_check(const uint8_t *blob, int32_t len)
{
    uint32_t n;
    uint64_t want;
    if (blob == NULL || len < IMG_HEADER + 4)
        return FW_IMG_SHORT;
    if (crc32_ieee(blob, (uint32_t)len - 4u) != rdu32(blob + len - 4))
        return FW_IMG_CRC;
    if (memcmp(blob, "HPTI", 4) != 0)
        return FW_IMG_MAGIC;
    if ((blob[4] | (blob[5] << 8)) != 1)
        return FW_IMG_VERSION;
    if ((blob[6] | (blob[7] << 8)) != IMG_HEADER)
        return FW_IMG_HEADER;
    n = rdu32(blob + 8);
    want = (uint64_t)IMG_HEADER + 12u * (uint64_t)n + 4u;
    if ((uint64_t)(uint32_t)len != want)
        return FW_IMG_SIZE;
    if (blob[56] != 0 || blob[57] != 0 || blob[58] != 16)
        return FW_IMG_QFORMAT;
    if (!(rdu32(blob + 12) < n))
        return FW_IMG_INDEX;
    if (!(rd32(blob + 32) < rd32(blob + 36)))
        return FW_IMG_LIMITS;
    return FW_IMG_OK;
}

/* r(k), u_c(k), g(k) of a verified image (k < n). */
#define IMG_REF(isr, k) rd32((isr)->image + IMG_HEADER + 4 * (k))
#define IMG_UC(isr, k) rd32((isr)->image + IMG_HEADER + 4 * ((isr)->n + (k)))
#define IMG_GAIN(isr, k) rd32((isr)->image + IMG_HEADER + 4 * (2 * (isr)->n + (k)))

/* u_c(k) + the amplifier-lag lead (isr.py lead_table, here per tick instead
 * of a table): ff_lead (Q16 ticks) x (u_c(k+8) - u_c(k-8)) / 16, rounded
 * half up (the floor of (x + 2**19) / 2**20), cyclic; ff_lead 0: u_c(k).
 * int64: |u_c difference| < 2**32, ff_lead < 2**31. */
#define LEAD_HALF_SPAN 8
static int32_t uc_at(const struct fw_isr *isr, int32_t k)
{
    int32_t uc = IMG_UC(isr, k), n = isr->n, kp, km;
    if (!isr->ff_lead)
        return uc;
    kp = (k + LEAD_HALF_SPAN) % n;
    km = ((k - LEAD_HALF_SPAN) % n + n) % n;
    return (int32_t)(uc + fw_asr64(((int64_t)IMG_UC(isr, kp) - IMG_UC(isr, km)) * isr->ff_lead
                                   + ((int64_t)1 << 19), 20));
}

/* retract_target: the u_c extreme that raises the punch (min u_c when most
 * g < 0, else max), clamped into the soft limits. */
static int32_t retract_target(const struct fw_isr *isr)
{
    int32_t k, neg = 0, lo = INT32_MAX, hi = INT32_MIN, t;
    for (k = 0; k < isr->n; k++) {
        int32_t uc = IMG_UC(isr, k);
        if (IMG_GAIN(isr, k) < 0)
            neg++;
        if (uc < lo)
            lo = uc;
        if (uc > hi)
            hi = uc;
    }
    t = (2 * (int64_t)neg >= isr->n) ? lo : hi;
    return fw_clamp(t, isr->smin, isr->smax);
}

/* -- parameter banks -------------------------------------------------------- */

/* gain_tables + segment_table + window_table of isr.py into a bank. */
static int32_t build_bank(const struct fw_isr *isr, struct fw_bank *b, const struct fw_params *p)
{
    int32_t m, j, k, nseg, nk;
    uint32_t a = 0, z = 0;
    if (p->n_segments < 1 || p->n_segments > FW_MAX_SEGMENTS)
        return -1;
    for (m = 0; m < FW_N_MODES; m++) {
        nseg = m == FW_MODE_PIECEWISE ? p->n_segments : 1;
        for (j = 0; j < FW_MAX_SEGMENTS; j++) {
            const struct fw_gains *s = m == FW_MODE_PIECEWISE ? &p->segments[j] : &p->fixed;
            struct fw_gains *g = &b->gains[m][j];
            if (j >= nseg) {
                g->from_count = g->kp = g->ki = g->kd = g->eps = 0;
                continue;
            }
            g->from_count = s->from_count;
            g->kp = s->kp;
            g->ki = (m == FW_MODE_PID || m == FW_MODE_PIECEWISE) ? s->ki : 0;
            g->kd = (m == FW_MODE_PD || m == FW_MODE_PID || m == FW_MODE_PIECEWISE) ? s->kd : 0;
            g->eps = s->eps;
        }
    }
    if (isr->image_ok) {
        a = rdu32(isr->image + 48);
        z = rdu32(isr->image + 52);
    }
    nk = isr->n < FW_SEG_TABLE ? isr->n : FW_SEG_TABLE;
    j = 0;
    for (k = 0; k < FW_SEG_TABLE; k++) {
        int32_t in;
        while (j + 1 < p->n_segments && k >= p->segments[j + 1].from_count)
            j++;
        if (k >= nk || !isr->image_ok)
            in = 0;
        else if (p->pid_always)
            in = 1;
        else if (a <= z)
            in = a <= (uint32_t)k && (uint32_t)k <= z;
        else
            in = (uint32_t)k >= a || (uint32_t)k <= z;
        b->w[k] = (uint8_t)(in ? j + 1 : 0);
    }
    return 0;
}

void fw_set_mode(struct fw_isr *isr, int32_t mode)
{
    isr->mode = mode;
}

int32_t fw_stage(struct fw_isr *isr, const struct fw_params *params)
{
    isr->shadow_pending = 0;
    if (build_bank(isr, &isr->banks[!isr->bank], params) != 0)
        return -1;
    isr->shadow_pending = 1;
    return 0;
}

/* -- make_controller ---------------------------------------------------------- */

int32_t fw_init(struct fw_isr *isr, const uint8_t *image, int32_t image_len, const struct fw_params *p,
                int32_t *ring_buf, int32_t ring_records)
{
    int32_t res = image == NULL ? FW_IMG_SHORT : fw_image_check(image, image_len);
    struct fw_sup *s = &isr->sup;
    int32_t i;
    memset(isr, 0, sizeof *isr);
    isr->ring.buf = ring_buf;
    isr->ring.capacity = ring_records;
    isr->image_ok = res == FW_IMG_OK;
    isr->image = isr->image_ok ? image : NULL;
    isr->n = isr->image_ok ? (int32_t)rdu32(image + 8) : 1;
    if (isr->image_ok) {
        isr->smin = rd32(image + 32);
        isr->smax = rd32(image + 36);
    } else {
        isr->smin = INT32_MIN;
        isr->smax = INT32_MAX;
    }
    /* faults + supervisor */
    fw_faults_clear(&isr->faults);
    for (i = 0; i < FW_N_FAULTS; i++)
        isr->faults.count[i] = 0;
    s->state = FW_INIT;
    s->image_ok = isr->image_ok;
    s->auto_pending = p->auto_start ? 1 : 0;
    s->mode_request = -1;
    s->hb_nmt = -1;
    s->hb_timeout_us = p->servo_hb_timeout_us;
    s->pos_max_age_us = p->servo_pos_max_age_us;
    s->timeout_pulses = p->timeout_pulses;
    s->timeout_max_us = p->timeout_max_us;
    s->last_k = -1;
    if (!isr->image_ok)
        fw_sup_latch(isr, FW_F_BAD_IMAGE, -1, 0);
    /* the ISR */
    isr->pid_always = p->pid_always;
    if (build_bank(isr, &isr->banks[0], p) != 0)
        return -1;
    isr->rate = p->slider_rate_cu;
    isr->shift = 32 + p->output_shift;
    isr->jump = p->jump_counts;
    isr->ferr_limit = p->ferr_limit;
    isr->ferr_time_us = p->ferr_time_us;
    isr->stop_decel = p->stop_decel;
    isr->stop_ceil = (int32_t)(((int64_t)p->stop_decel + 0xFFFF) >> 16);
    isr->stop_margin = p->stop_margin_cu;
    isr->e2e_mask = (p->e2e_window >= 32) ? 0xFFFFFFFFu : ((1u << p->e2e_window) - 1u);
    isr->e2e_max = p->e2e_max_errors;
    isr->armed_hold = p->armed_hold ? 1 : 0;
    isr->quick_stop = p->safe_quick_stop ? 1 : 0;
    isr->retract = (p->safe_retract && isr->image_ok) ? 1 : 0;
    isr->retract_cu = isr->image_ok ? retract_target(isr) : 0;
    isr->pos_window = p->servo_pos_window_cu;
    isr->pos_still = p->servo_pos_still_cu;
    fw_pid_init(&isr->pid, p->u_limit, p->du_limit, p->fade_limit);
    isr->bleed = p->engage_bleed;
    isr->filt = p->corr_filter;
    isr->ff_lead = isr->image_ok ? p->ff_lead : 0;
    isr->catch_accel = p->catch_accel;
    isr->catch_speed = p->catch_speed;
    fw_set_mode(isr, p->mode);
    fw_e2e_rx_init(&isr->rx, p->sensor_data_id, PRESS_SENSOR_FRAME_LENGTH, p->e2e_max_delta);
    fw_e2e_tx_init(&isr->txp, p->command_data_id, PRESS_SERVO_COMMAND_LENGTH);
    return res;
}

/* -- the interrupt ---------------------------------------------------------------- */

/* Isr.approach: the step from up to target, limited towards a soft limit so
 * that a stop at stop_decel (Q16 cu/tick^2) ends stop_margin inside it:
 * s <= isqrt(2 b d) - ceil(b), d = limit - margin - up (capped). */
static int64_t approach(const struct fw_isr *isr, int32_t up, int64_t target)
{
    int64_t s = target - up, d, x, m, c = isr->stop_ceil;
    if (s > 0) {
        d = (int64_t)isr->smax - isr->stop_margin - up;
    } else if (s < 0) {
        d = (int64_t)up - isr->smin - isr->stop_margin;
        s = -s;
    } else {
        return target;
    }
    if (d <= 0)
        return up;
    if (d > FW_APPROACH_CAP)
        d = FW_APPROACH_CAP;
    x = ((int64_t)isr->stop_decel * d) >> 15;
    if (s <= FW_APPROACH_CAP && (s + c) * (s + c) <= x)
        return target;
    m = (int64_t)fw_isqrt64((uint64_t)x) - c;
    if (m <= 0)
        return up;
    return target > up ? (int64_t)up + m : (int64_t)up - m;
}

int32_t fw_retract_step(const struct fw_isr *isr, int32_t up, int32_t steps)
{
    int64_t goal = isr->retract_cu;
    int64_t lim = (int64_t)isr->rate * steps;
    if (isr->stop_decel) {
        /* one tick after the other along the approach limit */
        int64_t rate = isr->rate, nxt;
        while (steps > 0 && up != goal) {
            nxt = goal - up > rate ? up + rate : ((int64_t)up - goal > rate ? up - rate : goal);
            up = (int32_t)approach(isr, up, nxt);
            steps--;
        }
        return up;
    }
    if (goal - up > lim)
        return (int32_t)(up + lim);
    if ((int64_t)up - goal > lim)
        return (int32_t)(up - lim);
    return (int32_t)goal;
}

static const uint8_t *send(struct fw_isr *isr, int32_t enable, int32_t qs, int32_t k, int32_t target)
{
    struct press_servo_command_t cmd;
    cmd.command_crc = 0;
    cmd.command_alive = 0;
    cmd.enable = (uint8_t)enable;
    cmd.quick_stop = (uint8_t)qs;
    cmd.crank_count_echo = (uint16_t)k;
    cmd.target_position = target;
    (void)press_servo_command_pack(isr->tx, &cmd, sizeof isr->tx);
    (void)fw_e2e_protect(&isr->txp, isr->tx, PRESS_SERVO_COMMAND_LENGTH);
    return isr->tx;
}

int32_t fw_command(struct fw_isr *isr, int32_t enable, int32_t qs, int32_t k, int32_t target, int32_t now_us)
{
    if (enable && (target > isr->smax || target < isr->smin)) {
        target = target > isr->smax ? isr->smax : isr->smin;
        fw_sup_latch(isr, FW_F_SOFT_LIMIT, k, now_us);
        if (isr->sup.state == FW_FAULT)
            qs = isr->quick_stop;
    }
    isr->up_prev = target;
    isr->up_valid = enable == 1;     /* after a disabled one: start from the confirmed position */
    isr->cmd_enabled = enable;
    send(isr, enable, qs, k, target);
    return target;
}

const uint8_t *fw_safe_command(struct fw_isr *isr, int32_t steps, int32_t now_us)
{
    int32_t up, target;
    if (isr->up_valid)
        up = isr->up_prev;
    else
        up = isr->servo_actual_valid ? isr->servo_actual : isr->retract_cu;
    target = isr->retract ? fw_retract_step(isr, up, steps) : up;
    (void)fw_command(isr, 1, isr->quick_stop, isr->k_prev, target, now_us);
    return isr->tx;
}

int32_t fw_on_servo_position(struct fw_isr *isr, int32_t actual_cu, int32_t now_us)
{
    int32_t confirmed;
    if (actual_cu > isr->smax || actual_cu < isr->smin)
        return FW_POS_RANGE;
    if (isr->cmd_enabled) {
        int64_t d = (int64_t)actual_cu - isr->up_prev;     /* int64: no overflow */
        if (d > isr->pos_window || -d > isr->pos_window)
            return FW_POS_DISAGREE;
        confirmed = 1;
    } else {
        int64_t d = (int64_t)actual_cu - isr->pos_candidate;
        confirmed = isr->pos_candidate_valid && -(int64_t)isr->pos_still <= d && d <= isr->pos_still;
    }
    isr->pos_candidate = actual_cu;
    isr->pos_candidate_valid = 1;
    if (!confirmed) {
        fw_sup_withdraw_servo_position(isr);
        return FW_POS_UNCONFIRMED;
    }
    isr->servo_actual = actual_cu;
    isr->servo_actual_valid = 1;
    fw_sup_on_servo_position(isr, now_us);
    return FW_POS_OK;
}

/* Isr.crank_resync: follow the crank past a frame that failed the
 * crank-count check (not used).  In sequence, the reference count advances
 * one pulse; FW_RESYNC_FRAMES consecutive failing frames that agree with
 * each other (in sequence, count + 1, y within jump) re-reference it. */
static void crank_resync(struct fw_isr *isr, int32_t k, int32_t y, int32_t in_sequence, int32_t now_us)
{
    int32_t kc;
    int64_t dy;
    if (in_sequence) {
        int32_t kk = isr->k_prev + 1;
        isr->k_prev = kk >= isr->n ? 0 : kk;
        isr->last_arrival = now_us;
    }
    kc = isr->resync_k + 1;
    if (kc >= isr->n)
        kc = 0;
    dy = (int64_t)y - isr->resync_y;
    if (isr->resync_n && in_sequence && k == kc && -(int64_t)isr->jump <= dy && dy <= isr->jump)
        isr->resync_n += 1;
    else
        isr->resync_n = 1;
    isr->resync_k = k;
    isr->resync_y = y;
    if (isr->resync_n >= FW_RESYNC_FRAMES) {
        isr->k_prev = k;
        isr->ky_prev = k;
        isr->y_prev = y;
        isr->last_arrival = now_us;
        isr->resync_n = 0;
        if (isr->crank_resyncs < INT32_MAX)
            isr->crank_resyncs += 1;
    }
}

const uint8_t *fw_on_sensor_frame(struct fw_isr *isr, const uint8_t *data, int32_t len, int32_t now_us)
{
    struct fw_sup *sup = &isr->sup;
    struct fw_pid *pid = &isr->pid;
    struct press_sensor_frame_t sf;
    int32_t status, enc_fault, k, y, used, dk, flags, state, up_prev;
    int32_t r, uc, g, e, ee, corr, seg, u, enable, qs, ext, target, sent;
    int32_t *rec;
    uint32_t hist;

    status = fw_e2e_check(&isr->rx, data, len);
    if (len != PRESS_SENSOR_FRAME_LENGTH || press_sensor_frame_unpack(&sf, data, (size_t)len) != 0)
        return NULL;                            /* Python: the codec raises ValueError here */
    enc_fault = sf.encoder_fault;
    k = sf.crank_count;
    y = sf.linear_count;
    used = status <= FW_E2E_OK_SOME_LOST;
    hist = ((isr->e2e_hist << 1) | (used ? 0u : 1u)) & isr->e2e_mask;
    isr->e2e_hist = hist;
    if (hist && fw_popcount32(hist) > isr->e2e_max)
        fw_sup_latch(isr, FW_F_E2E, k, now_us);
    /* 1. plausibility */
    dk = 1;
    flags = 0;
    if (used) {
        if (!isr->image_ok) {
            used = 0;
        } else if (enc_fault || k >= isr->n) {
            fw_sup_latch(isr, FW_F_SENSOR_PLAUSIBILITY, k, now_us);
            used = 0;
            isr->have_prev = 0;
        } else if (isr->have_prev) {
            dk = k - isr->k_prev;
            if (dk < 0)
                dk += isr->n;
            if (dk != 1 && (status == FW_E2E_OK || dk < 1 || dk > 15)) {
                fw_sup_latch(isr, FW_F_SENSOR_PLAUSIBILITY, k, now_us);
                used = 0;
                crank_resync(isr, k, y, status == FW_E2E_OK, now_us);
            } else {
                isr->resync_n = 0;
                int32_t dky = k - isr->ky_prev;
                int64_t dy, bound;
                if (dky <= 0)
                    dky += isr->n;
                dy = (int64_t)y - isr->y_prev;
                bound = (int64_t)isr->jump * dky;
                if (dy > bound || -dy > bound) {
                    fw_sup_latch(isr, FW_F_ENCODER_JUMP, k, now_us);
                    used = 0;
                    isr->k_prev = k;
                    isr->last_arrival = now_us;
                } else if (dk == 1) {
                    uint32_t dt = (uint32_t)now_us - (uint32_t)isr->last_arrival;
                    if (0u < dt && dt <= (uint32_t)INT32_MAX) {
                        int32_t p = sup->period_us;
                        /* EMA weight 1/8, floor shift (Python >>) */
                        sup->period_us = p == 0 ? (int32_t)dt
                                                : (int32_t)(p + fw_asr64((int64_t)dt - p, 3));
                    }
                }
            }
        }
        if (used) {
            isr->k_prev = k;
            isr->ky_prev = k;
            isr->y_prev = y;
            isr->last_arrival = now_us;
            sup->sensor_last_us = now_us;
            sup->last_k = k;
            if (!isr->have_prev) {
                isr->have_prev = 1;
                sup->sensor_seen = 1;
            }
            flags = F_USED;
        }
    }
    state = sup->state;
    up_prev = isr->up_prev;
    /* 2.-3. table look-up, error, PID, correction */
    r = uc = g = e = corr = seg = 0;
    if (used && isr->image_ok) {
        const struct fw_bank *bank = &isr->banks[isr->bank];
        int32_t w = bank->w[k];
        r = IMG_REF(isr, k);
        uc = uc_at(isr, k);
        g = IMG_GAIN(isr, k);
        e = fw_sub_sat(r, y);
        isr->last_e = e;
        if (w && state == FW_RUNNING && isr->mode != FW_MODE_OPEN) {
            const struct fw_gains *gs;
            if (isr->mode == FW_MODE_PIECEWISE)
                seg = w - 1;
            ee = e;
            if (isr->bleed) {
                /* engage on the open-loop offset: off (Q16 counts) moves to 0 by bleed per tick */
                int64_t off, b = isr->bleed;
                if (!isr->loop_was_on)
                    isr->off = fw_clamp(e, -32767, 32767) * 65536;
                off = isr->off;
                off = off > b ? off - b : (off < -b ? off + b : 0);
                isr->off = (int32_t)off;
                ee = fw_sat32((int64_t)e - fw_asr64(off + 0x8000, 16));
            }
            if (!isr->loop_was_on) {
                fw_pid_start(pid, ee);
                isr->loop_was_on = 1;
            }
            gs = &bank->gains[isr->mode][seg];
            u = fw_pid_step(pid, ee, gs->kp, gs->ki, gs->kd, gs->eps, isr->ext_sat);
            flags |= pid->flags | F_LOOP;
        } else {
            isr->loop_was_on = 0;
            u = fw_pid_fade(pid);
            if (isr->shadow_pending) {
                /* parameter change: swap the shadow bank in (loop open) */
                isr->bank = !isr->bank;
                isr->shadow_pending = 0;
                isr->param_swaps = (int32_t)(((uint32_t)isr->param_swaps + 1u) & (uint32_t)INT32_MAX);
            }
            if (sup->mode_request >= 0) {
                fw_set_mode(isr, sup->mode_request);
                sup->mode_request = -1;
            }
        }
        if (u) {
            /* corr = u*g / 2**(32+S), RHAZ, SATURATE (|u*g| < 2**62) */
            corr = fw_shr_sat((int64_t)u * g, isr->shift);
        }
        if (isr->filt) {
            /* two first-order stages in Q8 cu, c += (x - c) * a >> 16 (floor), 64-bit */
            int64_t a = isr->filt;
            int64_t c1 = isr->cf1 + fw_asr64(((int64_t)corr * 256 - isr->cf1) * a, 16);
            int64_t c2 = isr->cf2 + fw_asr64((c1 - isr->cf2) * a, 16);
            isr->cf1 = c1;
            isr->cf2 = c2;
            corr = fw_sat32(fw_asr64(c2 + 0x80, 8));
        }
        /* following error (RUNNING only) */
        if (state == FW_RUNNING && ((int64_t)e > isr->ferr_limit || -(int64_t)e > isr->ferr_limit)) {
            if (!isr->ferr_on) {
                isr->ferr_on = 1;
                isr->ferr_t0 = now_us;
            } else if ((uint32_t)now_us - (uint32_t)isr->ferr_t0 > (uint32_t)isr->ferr_time_us) {
                fw_sup_latch(isr, FW_F_FOLLOWING_ERROR, k, now_us);
                state = sup->state;
            }
        } else if (isr->ferr_on) {
            isr->ferr_on = 0;
        }
    }
    /* 4. the slider target */
    if (!isr->up_valid)
        up_prev = isr->servo_actual_valid ? isr->servo_actual : uc;
    enable = 1;
    qs = 0;
    ext = 0;
    if (state == FW_RUNNING || (state == FW_ARMED && (!isr->armed_hold || sup->start_pending))) {
        int64_t t, lim, want = 0;
        if (used) {
            want = fw_sat32((int64_t)uc + corr);
            t = want;
            if (isr->catch_accel) {
                /* catch-up: the plan plus an offset d that goes to 0 at bounded
                 * acceleration and speed relative to the plan (isr.py step 4) */
                int64_t d, v, m, reach, step, ca = isr->catch_accel;
                if (!isr->follow) {
                    /* the output starts following from a held target: the slider
                     * stands, the offset starts at minus the plan's speed (v: its
                     * speed towards d = 0, Q8) */
                    int64_t rel = (int64_t)uc_at(isr, k == 0 ? isr->n - 1 : k - 1) - uc;
                    d = fw_sat32((int64_t)up_prev - want);
                    v = d > 0 ? -rel : rel;
                    if (v > ((int64_t)1 << 22))
                        v = (int64_t)1 << 22;
                    else if (v < -((int64_t)1 << 22))
                        v = -((int64_t)1 << 22);
                    v *= 256;
                    isr->catch_off = (int32_t)d;
                    isr->catch_v = d ? (int32_t)v : 0;
                    isr->follow = 1;
                    t = d ? up_prev : want;             /* this tick the slider stands */
                } else if (isr->catch_off) {
                    d = isr->catch_off;
                    m = d > 0 ? d : -d;
                    v = isr->catch_v;
                    /* from v, stepping v/256 and braking by a per tick, the offset
                     * travels v (v + a) / 2a / 256 cu: Q16 compare with 2 a m (< 2**62) */
                    reach = ca * m * 512;
                    if (v < 0)
                        v += ca;
                    else if ((v + ca) * (v + ca + ca) <= reach)
                        v += ca;
                    else if (v * (v + ca) > reach)
                        v = v > ca + ca ? v - ca : ca;
                    if (v > isr->catch_speed)
                        v = v - ca > isr->catch_speed ? v - ca : isr->catch_speed;
                    step = fw_asr64(v + 0x80, 8);
                    if (step == 0 && v > 0)
                        step = 1;
                    if (step < m) {
                        d = d > 0 ? d - step : d + step;
                    } else if (v <= ca + ca + 512) {    /* arrived: within 2 a + 2 cu/tick of the plan's speed */
                        d = 0;
                        v = 0;
                    } else {                            /* too fast to stop: through the plan, turn back */
                        m = step > m ? step - m : 1;
                        d = d > 0 ? -m : m;
                        v = -v;
                    }
                    isr->catch_v = (int32_t)v;
                    t = fw_sat32(want + d);
                }
            }
        } else {
            t = up_prev;
        }
        t = fw_sat32(t);
        lim = (int64_t)isr->rate * dk;
        if (t - up_prev > lim) {
            t = up_prev + lim;
            flags |= F_SLIDER_RATE;
            ext = 1;
        } else if ((int64_t)up_prev - t > lim) {
            t = up_prev - lim;
            flags |= F_SLIDER_RATE;
            ext = -1;
        }
        if (isr->stop_decel) {
            int64_t a = approach(isr, up_prev, t);
            if (a != t) {
                flags |= F_SLIDER_RATE;
                ext = t > up_prev ? 1 : -1;
                t = a;
            }
        }
        if (used && isr->catch_accel)
            isr->catch_off = fw_sat32(t - want);        /* what the rate limit and the approach left of the catch-up */
        if (t > isr->smax) {
            t = isr->smax;
            flags |= F_SOFT_MAX;
            ext = 1;
            fw_sup_latch(isr, FW_F_SOFT_LIMIT, k, now_us);
        } else if (t < isr->smin) {
            t = isr->smin;
            flags |= F_SOFT_MIN;
            ext = -1;
            fw_sup_latch(isr, FW_F_SOFT_LIMIT, k, now_us);
        }
        target = (int32_t)t;                    /* inside smin..smax */
        if (sup->state == FW_FAULT) {
            if (!(flags & (F_SOFT_MAX | F_SOFT_MIN)))
                target = up_prev;
            qs = isr->quick_stop;
            ext = 0;
        }
    } else if (state == FW_ARMED || state == FW_FAULT) {
        isr->follow = 0;
        target = up_prev;
        if (state == FW_FAULT) {
            qs = isr->quick_stop;
            if (isr->retract)
                target = fw_retract_step(isr, up_prev, 1);
        }
    } else {
        isr->follow = 0;
        enable = 0;
        if (isr->servo_actual_valid)
            target = isr->servo_actual;
        else if (used && isr->image_ok)
            target = uc;
        else
            target = up_prev;
    }
    /* start interlock */
    if (state == FW_ARMED && sup->start_pending && used && isr->image_ok && !(flags & F_SLIDER_RATE)
        && !isr->catch_off && (int64_t)-isr->ferr_limit <= e && e <= isr->ferr_limit)
        fw_sup_go_running(isr);
    isr->ext_sat = g < 0 ? -ext : ext;
    if (enable)
        flags |= F_ENABLE;
    if (qs)
        flags |= F_QUICKSTOP;
    /* 5. the answer, echoing the frame's crank count (fw_command: the soft
     * limits hold by construction) */
    sent = fw_command(isr, enable, qs, k, target, now_us);
    if (sent != target) {
        flags |= (target > sent ? F_SOFT_MAX : F_SOFT_MIN) | (isr->quick_stop ? F_QUICKSTOP : 0);
        target = sent;
    }
    /* 6. telemetry */
    if (isr->ring.buf != NULL && isr->ring.capacity > 0) {
        rec = isr->ring.buf + (size_t)isr->ring.head * FW_RECORD_FIELDS;
        rec[0] = isr->seq;
        rec[1] = now_us;
        rec[2] = k;
        rec[3] = r;
        rec[4] = y;
        rec[5] = e;
        rec[6] = pid->p;
        rec[7] = pid->i;
        rec[8] = pid->d;
        rec[9] = pid->u;
        rec[10] = corr;
        rec[11] = uc;
        rec[12] = target;
        rec[13] = flags;
        rec[14] = sup->state | (isr->mode << 4) | (seg << 8);
        rec[15] = (int32_t)isr->faults.flags;
        rec[16] = status;
        rec[17] = 0;
        rec[18] = 0;
        rec[19] = sup->period_us;
        isr->ring.head = isr->ring.head + 1 == isr->ring.capacity ? 0 : isr->ring.head + 1;
        isr->ring.written = (int32_t)(((uint32_t)isr->ring.written + 1u) & 0x7FFFFFFFu);
    }
    isr->seq = isr->seq < INT32_MAX ? isr->seq + 1 : 0;
    return isr->tx;
}
