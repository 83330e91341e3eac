/* fw_e2e.c -- end-to-end protection of CAN frames (C port of bus/e2e.py:
 * LeanChecker and Protector).
 *
 * Frame layout: byte 0 CRC8 SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF,
 * not reflected) over the message's 16-bit data id (2 bytes, little endian)
 * then bytes 1 .. length-1; byte 1 bits 0-3 the alive counter 0..14.
 *
 * Receiver, per reception, in bus/e2e.py's order: wrong length or CRC
 * mismatch -> CRC_ERROR (state untouched); counter 15 -> WRONG_SEQUENCE
 * (untouched); first valid frame -> OK (synchronise); delta = (counter -
 * last) mod 15: 0 REPEATED, 1 OK, 2 .. max_delta + no_new (<= 14)
 * OK_SOME_LOST, else WRONG_SEQUENCE and resynchronise.  A missed reception
 * (data NULL) is NO_NEW_DATA and widens the tolerated jump by one.
 *
 * The CRC is the byte-wise table-driven register (bus/e2e.py computes the
 * same value with per-position tables; tests compare them on every status).
 * The 256-entry table is built once from the polynomial into static
 * storage by the first init (fw_e2e_rx_init / fw_e2e_tx_init, called by
 * fw_init), never inside the interrupt.
 * Integers only; counters are int32 (counts saturate at INT32_MAX).
 */
#include "fw_isr.h"

#define CRC_POLY 0x1Du
#define CRC_INIT 0xFFu
#define CRC_XOROUT 0xFFu
#define COUNTER_MAX 14
#define COUNTER_MOD 15

static uint8_t crc_table[256];
static int32_t crc_ready;

static void crc_build(void)
{
    int32_t b, j;
    for (b = 0; b < 256; b++) {
        uint32_t r = (uint32_t)b;
        for (j = 0; j < 8; j++)
            r = (r & 0x80u) ? ((r << 1) ^ CRC_POLY) & 0xFFu : (r << 1) & 0xFFu;
        crc_table[b] = (uint8_t)r;
    }
    crc_ready = 1;
}

/* CRC8 SAE-J1850 over id (LE) + frame[1 .. length-1].  Reads frame[0 ..
 * length-1] only. */
uint8_t fw_e2e_crc(int32_t data_id, const uint8_t *frame, int32_t length)
{
    uint32_t r = CRC_INIT;
    int32_t j;
    if (!crc_ready)
        crc_build();
    r = crc_table[r ^ ((uint32_t)data_id & 0xFFu)];
    r = crc_table[r ^ (((uint32_t)data_id >> 8) & 0xFFu)];
    for (j = 1; j < length; j++)
        r = crc_table[r ^ frame[j]];
    return (uint8_t)(r ^ CRC_XOROUT);
}

static void count(struct fw_e2e_rx *rx, int32_t status)
{
    if (rx->counts[status] < INT32_MAX)
        rx->counts[status]++;
}

void fw_e2e_rx_init(struct fw_e2e_rx *rx, int32_t data_id, int32_t length, int32_t max_delta)
{
    int32_t i;
    if (!crc_ready)
        crc_build();
    rx->data_id = data_id;
    rx->length = length;
    rx->max_delta = max_delta;
    rx->last = -1;
    rx->expect = -1;
    rx->no_new = 0;
    rx->lost = 0;
    for (i = 0; i < FW_N_E2E; i++)
        rx->counts[i] = 0;
}

/* LeanChecker.check: the status of one reception (data NULL: none). */
int32_t fw_e2e_check(struct fw_e2e_rx *rx, const uint8_t *data, int32_t len)
{
    int32_t status, rx_c, delta;
    if (data == NULL) {
        if (rx->no_new < INT32_MAX)
            rx->no_new++;
        count(rx, FW_E2E_NO_NEW_DATA);
        return FW_E2E_NO_NEW_DATA;
    }
    if (len != rx->length || fw_e2e_crc(rx->data_id, data, len) != data[0]) {
        count(rx, FW_E2E_CRC_ERROR);
        return FW_E2E_CRC_ERROR;
    }
    rx_c = data[1] & 0xF;
    if (rx_c == rx->expect) {           /* the common case: the next counter */
        rx->last = rx_c;
        rx->expect = rx_c >= COUNTER_MAX ? 0 : rx_c + 1;
        rx->no_new = 0;
        count(rx, FW_E2E_OK);
        return FW_E2E_OK;
    }
    if (rx_c > COUNTER_MAX) {
        status = FW_E2E_WRONG_SEQUENCE; /* invalid sender, state untouched */
    } else if (rx->last < 0) {
        status = FW_E2E_OK;             /* first frame synchronises */
        rx->last = rx_c;
        rx->expect = rx_c >= COUNTER_MAX ? 0 : rx_c + 1;
        rx->no_new = 0;
    } else {
        delta = rx_c - rx->last;
        if (delta < 0)
            delta += COUNTER_MOD;
        if (delta == 0) {
            status = FW_E2E_REPEATED;
        } else {
            if (delta == 1) {
                status = FW_E2E_OK;
            } else if ((int64_t)delta <= (int64_t)rx->max_delta + rx->no_new && delta <= COUNTER_MAX) {
                status = FW_E2E_OK_SOME_LOST;
                if (rx->lost <= INT32_MAX - (delta - 1))
                    rx->lost += delta - 1;
            } else {
                status = FW_E2E_WRONG_SEQUENCE;
            }
            rx->last = rx_c;
            rx->expect = rx_c >= COUNTER_MAX ? 0 : rx_c + 1;
            rx->no_new = 0;
        }
    }
    count(rx, status);
    return status;
}

void fw_e2e_tx_init(struct fw_e2e_tx *tx, int32_t data_id, int32_t length)
{
    if (!crc_ready)
        crc_build();
    tx->data_id = data_id;
    tx->length = length;
    tx->counter = 0;
}

/* Protector.protect: counter nibble, CRC, advance the counter. */
int32_t fw_e2e_protect(struct fw_e2e_tx *tx, uint8_t *frame, int32_t len)
{
    int32_t c = tx->counter;
    if (len != tx->length)
        return -1;
    frame[1] = (uint8_t)((frame[1] & 0xF0u) | (uint32_t)c);
    frame[0] = fw_e2e_crc(tx->data_id, frame, len);
    tx->counter = c >= COUNTER_MAX ? 0 : c + 1;
    return 0;
}
