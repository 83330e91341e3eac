/* fw_run.c -- the vector runner: replays an event file (firmware/sil.py
 * writes it from a run of the Python firmware) through the C controller and
 * writes every output, for the host (SIL, callgrind) and the Cortex-M4
 * target under QEMU (PIL, files over semihosting).
 *
 *   fw_run EVENTS OUTPUTS
 *
 * Event file, little-endian int32 words: "FWEV", version, params size P,
 * P bytes of struct fw_params, image length L, L bytes (padded to 4), ring
 * records, event count, then per event 11 words: kind, now_us, a[6], len,
 * data[8] (a STAGE event is followed by P bytes of fw_params).  Output
 * file: "FWOU", version, fw_init result, then per event 25 words: kind,
 * result, tx[8], telemetry record[20], measured ticks; then the size and
 * bytes of the controller's state fields (fw_layout("isr") order, without
 * the ring descriptor and the banks).
 *
 * On the target the ISR call is timed with SysTick (processor clock,
 * counting down, 24 bits), which under QEMU's -icount advances with the
 * instructions executed; the file ends with the calibration: ticks of an
 * empty measurement and of a loop of a known instruction count.  The runner
 * (not the firmware) uses stdio, whose buffers newlib may allocate.
 */
#include <stdio.h>
#include <string.h>

#include "fw_isr.h"

#define EV_SENSOR 1
#define EV_HEARTBEAT 2
#define EV_OPERATOR 3
#define EV_POLL 4
#define EV_SERVO_POSITION 5
#define EV_SAFE_COMMAND 6
#define EV_SERVO_STATUS 7
#define EV_STAGE 8
#define EV_SET_MODE 9
#define EV_LATCH 10
#define EV_FIXED 11         /* a: op, a lo, a hi, b lo, b hi, s -> rec[0..1] = result lo, hi */
#define EV_PID_START 12     /* a: u_limit, du_limit, e: a fresh PID, started at e */
#define EV_PID_STEP 13      /* a: e, kp, ki, kd, eps, ext_sat -> rec = p, i, d, du, u, flags */

#define IMAGE_MAX (256 * 1024)
#define RING_MAX 8

static struct fw_isr isr;
static struct fw_params params, staged;
static uint8_t image[IMAGE_MAX];
static int32_t ring[RING_MAX * FW_RECORD_FIELDS];
static struct fw_pid vec_pid;

static int64_t join64(int32_t lo, int32_t hi)
{
    return (int64_t)(((uint64_t)(uint32_t)hi << 32) | (uint32_t)lo);
}

#ifdef FW_TARGET
#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
static void ticks_start(void)
{
    SYST_RVR = 0x00FFFFFFu;
    SYST_CVR = 0;
    SYST_CSR = 5u;                  /* enable, processor clock, no interrupt */
}
static uint32_t ticks_now(void) { return SYST_CVR; }
static uint32_t ticks_since(uint32_t t0) { return (t0 - SYST_CVR) & 0x00FFFFFFu; }
/* 2 * n + a few instructions: subs + bne per iteration */
static uint32_t known_loop(uint32_t n)
{
    uint32_t t0 = ticks_now();
    __asm__ volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(n) : : "cc");
    return ticks_since(t0);
}
#else
static void ticks_start(void) {}
static uint32_t ticks_now(void) { return 0; }
static uint32_t ticks_since(uint32_t t0) { (void)t0; return 0; }
static uint32_t known_loop(uint32_t n) { (void)n; return 0; }
#endif

static int rd_words(FILE *f, void *dst, size_t nbytes)
{
    return fread(dst, 1, nbytes, f) == nbytes ? 0 : -1;
}

static int32_t rd_i32(FILE *f, int *err)
{
    int32_t v = 0;
    if (rd_words(f, &v, 4) != 0)
        *err = 1;
    return v;
}

static void wr_i32(FILE *f, int32_t v) { fwrite(&v, 4, 1, f); }

int main(int argc, char **argv)
{
    FILE *in, *out;
    int err = 0;
    int32_t psize, ilen, nrec, nev, i, res;
    const uint8_t *region;
    int32_t region_size;
    if (argc < 3) {
        fprintf(stderr, "usage: fw_run EVENTS OUTPUTS\n");
        return 2;
    }
    in = fopen(argv[1], "rb");
    out = fopen(argv[2], "wb");
    if (in == NULL || out == NULL) {
        fprintf(stderr, "fw_run: cannot open %s or %s\n", argv[1], argv[2]);
        return 2;
    }
    if (rd_i32(in, &err) != 0x56455746 || rd_i32(in, &err) != 1) {
        fprintf(stderr, "fw_run: %s is not an event file of version 1\n", argv[1]);
        return 2;
    }
    psize = rd_i32(in, &err);
    if (psize != (int32_t)sizeof params || rd_words(in, &params, sizeof params) != 0) {
        fprintf(stderr, "fw_run: parameter block of %ld bytes, this build has %ld\n", (long)psize,
                (long)sizeof params);
        return 2;
    }
    ilen = rd_i32(in, &err);
    if (ilen < 0 || ilen > IMAGE_MAX || rd_words(in, image, (size_t)((ilen + 3) & ~3)) != 0) {
        fprintf(stderr, "fw_run: image of %ld bytes (at most %d)\n", (long)ilen, IMAGE_MAX);
        return 2;
    }
    nrec = rd_i32(in, &err);
    nev = rd_i32(in, &err);
    if (err || nrec < 1) {
        fprintf(stderr, "fw_run: truncated event file header\n");
        return 2;
    }
    if (nrec > RING_MAX)
        nrec = RING_MAX;
    ticks_start();
    res = fw_init(&isr, ilen > 0 ? image : NULL, ilen, &params, ring, nrec);
    wr_i32(out, 0x554F5746);
    wr_i32(out, 1);
    wr_i32(out, res);
    for (i = 0; i < nev; i++) {
        int32_t w[11];
        int32_t ret = 0, rec[FW_RECORD_FIELDS];
        uint8_t tx[8];
        const uint8_t *data = (const uint8_t *)&w[9];
        const uint8_t *o = NULL;
        uint32_t t = 0, t0;
        if (rd_words(in, w, sizeof w) != 0) {
            fprintf(stderr, "fw_run: truncated at event %ld\n", (long)i);
            return 2;
        }
        memset(tx, 0, sizeof tx);
        memset(rec, 0, sizeof rec);
        switch (w[0]) {
        case EV_SENSOR:
            t0 = ticks_now();
            o = fw_on_sensor_frame(&isr, data, w[8], w[1]);
            t = ticks_since(t0);
            ret = o != NULL;
            if (o != NULL)
                memcpy(rec, ring + (size_t)(isr.ring.head == 0 ? isr.ring.capacity - 1 : isr.ring.head - 1)
                                       * FW_RECORD_FIELDS, sizeof rec);
            break;
        case EV_HEARTBEAT: fw_sup_on_servo_heartbeat(&isr, w[2], w[1]); break;
        case EV_OPERATOR: ret = fw_sup_on_operator(&isr, w[2], w[3], w[1]); break;
        case EV_POLL: fw_sup_poll(&isr, w[1]); break;
        case EV_SERVO_POSITION: ret = fw_on_servo_position(&isr, w[2], w[1]); break;
        case EV_SAFE_COMMAND:
            o = fw_safe_command(&isr, w[2], w[1]);
            ret = 1;
            break;
        case EV_SERVO_STATUS: fw_sup_on_servo_status(&isr, w[2], w[3], w[4], w[1], w[5], w[6]); break;
        case EV_STAGE:
            if (rd_words(in, &staged, sizeof staged) != 0) {
                fprintf(stderr, "fw_run: truncated stage at event %ld\n", (long)i);
                return 2;
            }
            ret = fw_stage(&isr, &staged);
            break;
        case EV_SET_MODE: fw_set_mode(&isr, w[2]); break;
        case EV_LATCH: fw_sup_latch(&isr, w[2], w[3], w[1]); break;
        case EV_FIXED: {
            int64_t v = fw_vec_fixed(w[2], join64(w[3], w[4]), join64(w[5], w[6]), w[7]);
            rec[0] = (int32_t)(uint32_t)((uint64_t)v & 0xFFFFFFFFu);
            rec[1] = (int32_t)(uint32_t)((uint64_t)v >> 32);
            break;
        }
        case EV_PID_START:
            fw_pid_init(&vec_pid, w[2], w[3], 0);
            fw_pid_start(&vec_pid, w[4]);
            break;
        case EV_PID_STEP:
            ret = fw_pid_step(&vec_pid, w[2], w[3], w[4], w[5], w[6], w[7]);
            rec[0] = vec_pid.p;
            rec[1] = vec_pid.i;
            rec[2] = vec_pid.d;
            rec[3] = vec_pid.du;
            rec[4] = vec_pid.u;
            rec[5] = vec_pid.flags;
            break;
        default:
            fprintf(stderr, "fw_run: unknown event kind %ld\n", (long)w[0]);
            return 2;
        }
        if (o != NULL)
            memcpy(tx, o, 8);
        wr_i32(out, w[0]);
        wr_i32(out, ret);
        fwrite(tx, 1, 8, out);
        fwrite(rec, 4, FW_RECORD_FIELDS, out);
        wr_i32(out, (int32_t)t);
    }
    /* the state: every field of fw_layout("isr") but the ring descriptor (a
     * pointer) and the banks (compared by the tables), concatenated in table
     * order -- independent of the ABI's padding and pointer size */
    {
        const struct fw_field *fl = fw_layout("isr");
        region = (const uint8_t *)&isr;
        region_size = 0;
        for (i = 0; fl[i].name != NULL; i++)
            if (strcmp(fl[i].name, "ring") != 0 && strcmp(fl[i].name, "banks") != 0)
                region_size += fl[i].size;
        wr_i32(out, region_size);
        for (i = 0; fl[i].name != NULL; i++)
            if (strcmp(fl[i].name, "ring") != 0 && strcmp(fl[i].name, "banks") != 0)
                fwrite(region + fl[i].offset, 1, (size_t)fl[i].size, out);
    }
    /* calibration: an empty measurement, loops of 1000 and 2000 iterations */
    {
        uint32_t t0 = ticks_now();
        wr_i32(out, (int32_t)ticks_since(t0));
    }
    wr_i32(out, (int32_t)known_loop(1000));
    wr_i32(out, (int32_t)known_loop(2000));
    fclose(out);
    fclose(in);
    return 0;
}
