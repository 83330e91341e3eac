/* fw_layout.c -- layout tables of the contract's structs (fw_isr.h), so a
 * binding maps them by name instead of by a copied layout; and the
 * fixed-point operations as one exported function for the vector tests
 * (fw_fixed.h itself is inline). */
#include <string.h>

#include "fw_isr.h"
#include "fw_fixed.h"

#define FIELD(st, name) { #name, (int32_t)offsetof(struct st, name), (int32_t)sizeof(((struct st *)0)->name) },

#define GAINS_ROW(type, name, dim) FIELD(fw_gains, name)
#define PARAMS_ROW(type, name, dim) FIELD(fw_params, name)
#define FAULTS_ROW(type, name, dim) FIELD(fw_faults, name)
#define SUP_ROW(type, name, dim) FIELD(fw_sup, name)
#define PID_ROW(type, name, dim) FIELD(fw_pid, name)
#define RX_ROW(type, name, dim) FIELD(fw_e2e_rx, name)
#define TXP_ROW(type, name, dim) FIELD(fw_e2e_tx, name)
#define RING_ROW(type, name, dim) FIELD(fw_ring, name)
#define ISR_ROW(type, name, dim) FIELD(fw_isr, name)

static const struct fw_field gains_layout[] = { FW_GAINS_FIELDS(GAINS_ROW) { NULL, 0, 0 } };
static const struct fw_field params_layout[] = { FW_PARAMS_FIELDS(PARAMS_ROW) { NULL, 0, 0 } };
static const struct fw_field faults_layout[] = { FW_FAULTS_FIELDS(FAULTS_ROW) { NULL, 0, 0 } };
static const struct fw_field sup_layout[] = { FW_SUP_FIELDS(SUP_ROW) { NULL, 0, 0 } };
static const struct fw_field pid_layout[] = { FW_PID_FIELDS(PID_ROW) { NULL, 0, 0 } };
static const struct fw_field rx_layout[] = { FW_E2E_RX_FIELDS(RX_ROW) { NULL, 0, 0 } };
static const struct fw_field txp_layout[] = { FW_E2E_TX_FIELDS(TXP_ROW) { NULL, 0, 0 } };
static const struct fw_field ring_layout[] = {
    { "buf", (int32_t)offsetof(struct fw_ring, buf), (int32_t)sizeof(int32_t *) },
    FW_RING_FIELDS(RING_ROW) { NULL, 0, 0 } };
static const struct fw_field isr_layout[] = {
    { "ring", (int32_t)offsetof(struct fw_isr, ring), (int32_t)sizeof(struct fw_ring) },
    FW_ISR_FIELDS(ISR_ROW)
    { "banks", (int32_t)offsetof(struct fw_isr, banks), (int32_t)sizeof(((struct fw_isr *)0)->banks) },
    { NULL, 0, 0 } };

static const struct {
    const char *name;
    const struct fw_field *layout;
    int32_t size;
} tables[] = {
    { "gains", gains_layout, (int32_t)sizeof(struct fw_gains) },
    { "params", params_layout, (int32_t)sizeof(struct fw_params) },
    { "faults", faults_layout, (int32_t)sizeof(struct fw_faults) },
    { "sup", sup_layout, (int32_t)sizeof(struct fw_sup) },
    { "pid", pid_layout, (int32_t)sizeof(struct fw_pid) },
    { "rx", rx_layout, (int32_t)sizeof(struct fw_e2e_rx) },
    { "txp", txp_layout, (int32_t)sizeof(struct fw_e2e_tx) },
    { "ring", ring_layout, (int32_t)sizeof(struct fw_ring) },
    { "isr", isr_layout, (int32_t)sizeof(struct fw_isr) },
    { "bank", NULL, (int32_t)sizeof(struct fw_bank) },
};

const struct fw_field *fw_layout(const char *which)
{
    size_t i;
    for (i = 0; i < sizeof tables / sizeof tables[0]; i++)
        if (strcmp(tables[i].name, which) == 0)
            return tables[i].layout;
    return NULL;
}

int32_t fw_sizeof(const char *which)
{
    size_t i;
    for (i = 0; i < sizeof tables / sizeof tables[0]; i++)
        if (strcmp(tables[i].name, which) == 0)
            return tables[i].size;
    return -1;
}

int32_t fw_api_version(void)
{
    return FW_API_VERSION;
}

/* The ops of firmware/vectors.py fixed_ops.csv, by number (the binding maps
 * the names): operands as the CSV gives them (int64 for sat32, wrap32 and
 * shr_sat), result widened to int64.  op < 0 or unknown: INT64_MIN. */
int64_t fw_vec_fixed(int32_t op, int64_t a, int64_t b, int32_t s)
{
    int32_t a32 = (int32_t)a, b32 = (int32_t)b;
    switch (op) {
    case 0: return fw_sat32(a);
    case 1: return fw_wrap32(a);
    case 2: return fw_add_sat(a32, b32);
    case 3: return fw_sub_sat(a32, b32);
    case 4: return fw_add_wrap(a32, b32);
    case 5: return fw_sub_wrap(a32, b32);
    case 6: return fw_neg_sat(a32);
    case 7: return fw_abs_sat(a32);
    case 8: return fw_shr_sat(a, s);
    case 9: return fw_shl_sat(a32, s);
    case 10: return fw_mul_q(a32, b32, s);
    case 11: return fw_mul_q(a32, b32, s);   /* corr: u*g / 2**s */
    case 12: return fw_sat16(a);
    case 13: return fw_popcount32((uint32_t)a);
    case 14: return fw_asr64(a, s);
    default: return INT64_MIN;
    }
}
