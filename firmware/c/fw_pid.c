/* fw_pid.c -- integral-separated, piecewise, incremental PID in fixed point
 * (paper eqs. 11-14; C port of firmware/pid.py, same steps in the same
 * order):
 *
 * 1. de = e - e1, dde = de - de1                      Q0 counts, SATURATE
 * 2. P = Kp*de, D = Kd*dde                            Q16 x Q0 -> Q16, exact
 *                                                     int64, SATURATE to int32
 * 3. integral separation: I = Ki*e if |e| <= eps      Q16, SATURATE
 * 4. anti-windup: I = 0 when it would push an output at its limit (own, or
 *    the slider clamp reported by the ISR in ext_sat) further out
 * 5. du = P + I + D (int64, exact), clamped to +-du_limit   Q16 PU/tick
 * 6. u = u1 + du (int64, exact), clamped to +-u_limit       Q16 PU
 *
 * No rounding anywhere (no shifts); every sum is formed in int64 and
 * clamped, so no intermediate overflows.  Gains, eps and limits >= 0.
 */
#include "fw_isr.h"
#include "fw_fixed.h"

#define PID_F_INTEGRAL (1 << 0)
#define PID_F_I_HELD (1 << 1)
#define PID_F_RATE (1 << 2)
#define PID_F_SAT_HI (1 << 3)
#define PID_F_SAT_LO (1 << 4)

/* Pid(u_limit, du_limit): limits Q16 PU (per tick), state zero. */
void fw_pid_init(struct fw_pid *pid, int32_t u_limit, int32_t du_limit, int32_t fade_limit)
{
    pid->u_limit = u_limit;
    pid->du_limit = du_limit;
    pid->fade_limit = fade_limit ? fade_limit : du_limit;
    pid->e1 = 0;
    pid->de1 = 0;
    pid->u = 0;
    pid->p = 0;
    pid->i = 0;
    pid->d = 0;
    pid->du = 0;
    pid->flags = 0;
}

/* Engage at error e as if the loop had run on zero error: e1 = de1 = 0,
 * u kept (pid.py Pid.start). */
void fw_pid_start(struct fw_pid *pid, int32_t e)
{
    (void)e;
    pid->e1 = 0;
    pid->de1 = 0;
}

/* Loop open: u towards 0 by at most du_limit.  Returns u, Q16 PU.
 * No overflow (|u| <= u_limit). */
int32_t fw_pid_fade(struct fw_pid *pid)
{
    int32_t u = pid->u;
    int32_t lim = pid->fade_limit;
    if (u > lim)
        u -= lim;
    else if (u < -lim)
        u += lim;
    else
        u = 0;
    pid->u = u;
    pid->p = 0;
    pid->i = 0;
    pid->d = 0;
    pid->du = 0;
    pid->flags = 0;
    return u;
}

/* One tick of eq. 14 at error e (Q0) with Q16 gains kp, ki, kd and Q0
 * threshold eps; ext_sat +1/-1: the slider command was clamped last tick in
 * the direction of +u/-u.  Returns u(k), Q16 PU, |u| <= u_limit. */
int32_t fw_pid_step(struct fw_pid *pid, int32_t e, int32_t kp, int32_t ki, int32_t kd, int32_t eps,
                    int32_t ext_sat)
{
    int32_t de = fw_sat32((int64_t)e - pid->e1);
    int32_t dde = fw_sat32((int64_t)de - pid->de1);
    int32_t p = fw_sat32((int64_t)kp * de);
    int32_t d = fw_sat32((int64_t)kd * dde);
    int32_t i, flags;
    int64_t du, u, rl, lim;
    if ((int64_t)-eps <= e && e <= eps) {
        i = fw_sat32((int64_t)ki * e);
        flags = PID_F_INTEGRAL;
    } else {
        i = 0;
        flags = 0;
    }
    u = pid->u;
    lim = pid->u_limit;
    if (i > 0) {
        if (u >= lim || ext_sat > 0) {
            i = 0;
            flags |= PID_F_I_HELD;
        }
    } else if (i < 0) {
        if (u <= -lim || ext_sat < 0) {
            i = 0;
            flags |= PID_F_I_HELD;
        }
    }
    du = (int64_t)p + i + d;
    rl = pid->du_limit;
    if (!(-rl <= du && du <= rl)) {
        du = du > 0 ? rl : -rl;
        flags |= PID_F_RATE;
    }
    u += du;
    if (!(-lim <= u && u <= lim)) {
        if (u > 0) {
            u = lim;
            flags |= PID_F_SAT_HI;
        } else {
            u = -lim;
            flags |= PID_F_SAT_LO;
        }
    }
    pid->e1 = e;
    pid->de1 = de;
    pid->u = (int32_t)u;
    pid->p = p;
    pid->i = i;
    pid->d = d;
    pid->du = (int32_t)du;
    pid->flags = flags;
    return (int32_t)u;
}
