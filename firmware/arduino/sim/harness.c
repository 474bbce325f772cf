/* simavr harness for the camera-node firmware.
 *
 * Runs the real ELF on a simulated ATmega328P at 16 MHz and plays the node's two peers:
 *  - the XBee on the UART: bytes to feed at given simulated times (fed as fast as the UART's
 *    receive FIFO accepts, which simavr drains at the configured baud), and every byte the
 *    node transmits, stamped with the simulated time it was written to UDR0;
 *  - the PIXY on SPI: a frame (the raw bytes of one PIXY frame, MSB first) that the camera
 *    repeats every frame period, replaced at given simulated times; between frames, and when
 *    the frame is empty, it answers 0x00 (an idle PIXY).
 *    With -p pixy2 it plays a Pixy2 instead: silent (0x00) unless asked, it parses the
 *    requests the node sends (ae c1 type len payload) and answers each from the next transfer
 *    on (af c1 type len checksum payload, checksum = 16-bit sum of the payload bytes):
 *    getVersion (0x0e) with 0x0f (hardware 0x2200, firmware 3.0.18 "general"); getBlocks (0x20
 *    sigmap maxBlocks) with 0x21 and the current frame's blocks that sigmap selects (bits 0..6
 *    signatures 1..7, bit 7 colour codes), at most maxBlocks of them, once per frame, and
 *    with error 0x03 "busy" (-2) when no frame is new since the last getBlocks; anything else
 *    with error -1. Before -b BOOT_US every request gets "busy", as a booting Pixy2's does.
 *    A frame is then the getBlocks payload: 14-byte blocks, little-endian.
 *
 * Control channel: commands on stdin, one per line; answers on stdout. Times are simulated
 * microseconds since reset.
 *   rx <t_us> <hex>       queue bytes for the node's UART RX, from time t_us on
 *   pixy <t_us> <hex|->   from t_us, the PIXY's frame is these bytes ('-': sees nothing);
 *                         at most MAX_CHANGES not yet applied at a time
 *   run <t_us> [stop]     run until simulated time t_us (with "stop": or until the node has
 *                         written a byte); prints "tx <t_us> <hex byte>" for every byte the
 *                         node sent, then "ok <now_us>"
 *   quit
 * On start it prints "ready". simavr's own chatter goes to stderr.
 *
 *   harness FIRMWARE.elf [-n NODE_ID] [-f FRAME_PERIOD_US] [-q PIXY_PHASE_US] [-r RATE_PPM]
 *           [-p cmucam5|pixy2] [-b PIXY2_BOOT_US] [-F FOCAL_DPX]
 * -n writes NODE_ID to EEPROM byte 0, where the firmware reads its id.
 * -F writes the camera's focal length (0.1 px) to EEPROM bytes 1-2 (SPEC.md 5.5).
 * -r makes the node's resonator run fast (positive) or slow by RATE_PPM: the firmware still
 *    believes it runs at 16 MHz, so its millis() drifts against the harness's (true) time.
 *    The PIXY's frame clock is the node's own cycle counter, free-running like the camera's.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include <avr_eeprom.h>
#include <avr_spi.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>
#include <sim_time.h>

#define FREQ 16000000UL
#define PIXY_FRAME_MAX 512
#define MAX_CHANGES 4096

typedef struct {
  uint64_t t_us;
  uint8_t b;
} timed_byte_t;

typedef struct {
  uint64_t t_us;
  uint16_t len;
  uint8_t bytes[PIXY_FRAME_MAX];
} pixy_change_t;

static avr_t *avr;
static FILE *out;

/* UART */
static timed_byte_t *rxq;
static size_t rxq_len, rxq_cap, rxq_head;
static int uart_xoff;
static avr_irq_t *uart_in;
static timed_byte_t *txq;
static size_t txq_len, txq_cap;

/* PIXY */
static pixy_change_t *changes;
static size_t changes_len, changes_head;
static uint8_t frame[PIXY_FRAME_MAX];
static uint16_t frame_len;
static uint16_t frame_pos;
static int reload_pending;
static uint32_t frame_period_us = 20000;
static avr_irq_t *spi_in;
static int spi_byte_index; /* 0: first byte of a word (master sends 0x5A), 1: second */

/* Pixy2 */
#define P2_BLOCK_SIZE 14
static int pixy2_mode;
static uint64_t pixy2_boot_us;
static uint32_t frame_seq, served_seq; /* frames started; the last one getBlocks answered */
static uint8_t p2_resp[6 + 255];
static uint16_t p2_resp_len, p2_resp_pos;
static int p2_req_state; /* 0 seek sync, 1 type, 2 length, 3 payload */
static uint8_t p2_req_prev, p2_req_type, p2_req_len, p2_req_n, p2_req_payload[255];
static uint8_t p2_transfer(uint8_t in);

static double cycles_per_us = FREQ / 1e6;

static uint64_t now_us(void) { return (uint64_t)((double)avr->cycle / cycles_per_us); }

static void push_timed(timed_byte_t **q, size_t *len, size_t *cap, uint64_t t, uint8_t b) {
  if (*len == *cap) {
    *cap = *cap ? *cap * 2 : 1024;
    *q = realloc(*q, *cap * sizeof(**q));
    if (!*q) abort();
  }
  (*q)[*len].t_us = t;
  (*q)[*len].b = b;
  ++*len;
}

static void uart_tx_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  push_timed(&txq, &txq_len, &txq_cap, now_us(), (uint8_t)value);
}

static void uart_xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  uart_xoff = value != 0;
}

static void uart_xon_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (value) uart_xoff = 0;
}

static void feed_uart(void) {
  uint64_t t = now_us();
  while (rxq_head < rxq_len && rxq[rxq_head].t_us <= t && !uart_xoff) {
    avr_raise_irq(uart_in, rxq[rxq_head].b);
    ++rxq_head;
  }
}

/* The camera starts a new frame every frame period; the firmware sees it from the next word. */
static avr_cycle_count_t pixy_frame_tick(struct avr_t *a, avr_cycle_count_t when, void *param) {
  (void)param;
  (void)when;
  (void)a;
  uint64_t t = now_us();
  while (changes_head < changes_len && changes[changes_head].t_us <= t) {
    memcpy(frame, changes[changes_head].bytes, changes[changes_head].len);
    frame_len = changes[changes_head].len;
    ++changes_head;
  }
  reload_pending = 1;
  ++frame_seq;
  return when + (avr_cycle_count_t)frame_period_us * (FREQ / 1000000UL);
}

static void spi_out_hook(struct avr_irq_t *irq, uint32_t value, void *param) {
  (void)irq;
  (void)param;
  if (pixy2_mode) {
    avr_raise_irq(spi_in, p2_transfer((uint8_t)value));
    return;
  }
  /* The master opens each 16-bit word with 0x5A (0x5B when it sends a command); only switch
   * to a new frame on a word boundary so the firmware never sees half a word. */
  if (value == 0x5A || value == 0x5B) spi_byte_index = 0;
  if (spi_byte_index == 0 && reload_pending) {
    reload_pending = 0;
    frame_pos = 0;
  }
  uint8_t reply = 0;
  if (frame_pos < frame_len) reply = frame[frame_pos++];
  spi_byte_index ^= 1;
  avr_raise_irq(spi_in, reply);
}

static void p2_answer(uint8_t type, const uint8_t *payload, uint8_t len) {
  uint16_t cs = 0;
  for (uint8_t i = 0; i < len; ++i) cs = (uint16_t)(cs + payload[i]);
  p2_resp[0] = 0xaf;
  p2_resp[1] = 0xc1;
  p2_resp[2] = type;
  p2_resp[3] = len;
  p2_resp[4] = (uint8_t)(cs & 0xff);
  p2_resp[5] = (uint8_t)(cs >> 8);
  memcpy(p2_resp + 6, payload, len);
  p2_resp_len = (uint16_t)(6 + len);
  p2_resp_pos = 0;
}

static void p2_error(int8_t result) {
  uint8_t b = (uint8_t)result;
  p2_answer(0x03, &b, 1);
}

static void p2_request(void) {
  if (now_us() < pixy2_boot_us) {
    p2_error(-2);
    return;
  }
  if (p2_req_type == 0x0e) {
    static const uint8_t version[16] = {0x00, 0x22, 3, 0, 18, 0, 'g', 'e', 'n', 'e', 'r', 'a', 'l'};
    p2_answer(0x0f, version, sizeof(version));
  } else if (p2_req_type == 0x20 && p2_req_len == 2) {
    if (frame_seq == served_seq) {
      p2_error(-2);
      return;
    }
    served_seq = frame_seq;
    uint8_t out[255];
    uint8_t n = 0, count = 0;
    for (uint16_t off = 0; off + P2_BLOCK_SIZE <= frame_len && count < p2_req_payload[1];
         off += P2_BLOCK_SIZE) {
      const uint16_t sig = (uint16_t)(frame[off] | frame[off + 1] << 8);
      const uint8_t bit = sig >= 1 && sig <= 7 ? (uint8_t)(1u << (sig - 1)) : 0x80;
      if (!(p2_req_payload[0] & bit)) continue;
      memcpy(out + n, frame + off, P2_BLOCK_SIZE);
      n = (uint8_t)(n + P2_BLOCK_SIZE);
      ++count;
    }
    p2_answer(0x21, out, n);
  } else {
    p2_error(-1);
  }
}

/* One SPI transfer with the Pixy2: the byte it clocks out was loaded before the master's byte
 * arrived, so an answer starts on the transfer after the request's last byte. */
static uint8_t p2_transfer(uint8_t in) {
  const uint8_t reply = p2_resp_pos < p2_resp_len ? p2_resp[p2_resp_pos++] : 0;
  switch (p2_req_state) {
    case 0:
      if (p2_req_prev == 0xae && in == 0xc1) {
        p2_req_state = 1;
        in = 0;
      }
      p2_req_prev = in;
      break;
    case 1:
      p2_req_type = in;
      p2_req_state = 2;
      break;
    case 2:
      p2_req_len = in;
      p2_req_n = 0;
      p2_req_state = in ? 3 : 0;
      if (!in) p2_request();
      break;
    default:
      p2_req_payload[p2_req_n++] = in;
      if (p2_req_n == p2_req_len) {
        p2_req_state = 0;
        p2_request();
      }
      break;
  }
  return reply;
}

static void no_sleep(avr_t *a, avr_cycle_count_t howlong) {
  (void)a;
  (void)howlong; /* never pace the simulation to wall-clock time */
}

static int hexval(int c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

/* Parses hex into buf (at most cap bytes); returns the byte count or -1. */
static long parse_hex(const char *s, uint8_t *buf, size_t cap) {
  size_t n = 0;
  if (strcmp(s, "-") == 0) return 0;
  while (s[0] && s[1]) {
    int hi = hexval(s[0]), lo = hexval(s[1]);
    if (hi < 0 || lo < 0 || n >= cap) return -1;
    buf[n++] = (uint8_t)(hi << 4 | lo);
    s += 2;
  }
  return s[0] ? -1 : (long)n;
}

/* stop_on_tx: return as soon as the node has written a byte (the caller then knows a frame
 * has started and can hand over its answer in time). */
static void run_until(uint64_t t_us, int stop_on_tx) {
  while (now_us() < t_us) {
    feed_uart();
    int st = avr_run(avr);
    if (st == cpu_Done || st == cpu_Crashed) {
      fprintf(out, "error cpu stopped state %d at %llu\n", st, (unsigned long long)now_us());
      break;
    }
    if (stop_on_tx && txq_len) break;
  }
  for (size_t i = 0; i < txq_len; ++i)
    fprintf(out, "tx %llu %02x\n", (unsigned long long)txq[i].t_us, txq[i].b);
  txq_len = 0;
  fprintf(out, "ok %llu\n", (unsigned long long)now_us());
  fflush(out);
}

int main(int argc, char **argv) {
  const char *elf = NULL;
  int node_id = -1;
  long focal_dpx = -1;
  uint32_t phase_us = 0;
  double rate_ppm = 0;
  for (int i = 1; i < argc; ++i) {
    if (!strcmp(argv[i], "-n") && i + 1 < argc) node_id = atoi(argv[++i]);
    else if (!strcmp(argv[i], "-f") && i + 1 < argc) frame_period_us = (uint32_t)atol(argv[++i]);
    else if (!strcmp(argv[i], "-q") && i + 1 < argc) phase_us = (uint32_t)atol(argv[++i]);
    else if (!strcmp(argv[i], "-r") && i + 1 < argc) rate_ppm = atof(argv[++i]);
    else if (!strcmp(argv[i], "-b") && i + 1 < argc) pixy2_boot_us = strtoull(argv[++i], 0, 10);
    else if (!strcmp(argv[i], "-F") && i + 1 < argc) focal_dpx = atol(argv[++i]);
    else if (!strcmp(argv[i], "-p") && i + 1 < argc) {
      const char *type = argv[++i];
      if (!strcmp(type, "pixy2")) pixy2_mode = 1;
      else if (strcmp(type, "cmucam5")) {
        fprintf(stderr, "%s: -p takes cmucam5 or pixy2, not %s\n", argv[0], type);
        return 2;
      }
    }
    else elf = argv[i];
  }
  if (!elf) {
    fprintf(stderr, "usage: %s FIRMWARE.elf [-n NODE_ID] [-f FRAME_PERIOD_US] [-q PHASE_US] [-r PPM] "
            "[-p cmucam5|pixy2] [-b PIXY2_BOOT_US] [-F FOCAL_DPX]\n",
            argv[0]);
    return 2;
  }
  /* Keep the control channel for ourselves; simavr printf()s to stdout. */
  cycles_per_us = FREQ / 1e6 * (1.0 + rate_ppm * 1e-6);
  int ctl = dup(1);
  dup2(2, 1);
  out = fdopen(ctl, "w");

  elf_firmware_t fw;
  memset(&fw, 0, sizeof(fw));
  if (elf_read_firmware(elf, &fw) != 0) {
    fprintf(out, "error cannot read %s\n", elf);
    fflush(out);
    return 1;
  }
  avr = avr_make_mcu_by_name("atmega328p");
  if (!avr) return 1;
  avr_init(avr);
  avr->frequency = FREQ;
  avr->sleep = no_sleep;
  avr->log = LOG_WARNING;
  avr_load_firmware(avr, &fw);
  avr->frequency = FREQ;

  if (node_id >= 0) {
    uint8_t id = (uint8_t)node_id;
    avr_eeprom_desc_t d = {.ee = &id, .offset = 0, .size = 1};
    avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
  }
  if (focal_dpx >= 0) {
    uint8_t f[2] = {(uint8_t)(focal_dpx >> 8), (uint8_t)focal_dpx};
    avr_eeprom_desc_t d = {.ee = f, .offset = 1, .size = 2};
    avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
  }

  uint32_t flags = 0;
  avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
  flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
  avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
  uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                          uart_tx_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                          uart_xoff_hook, NULL);
  avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                          uart_xon_hook, NULL);
  /* On the ATmega328P simavr names the SPI 0, not '0' (simavr's avr_spi.h). */
  spi_in = avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_INPUT);
  avr_irq_t *spi_out = avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_OUTPUT);
  if (!uart_in || !spi_in || !spi_out) {
    fprintf(out, "error missing UART or SPI irq\n");
    fflush(out);
    return 1;
  }
  avr_irq_register_notify(spi_out, spi_out_hook, NULL);
  changes = calloc(MAX_CHANGES, sizeof(*changes));
  if (!changes) return 1;
  avr_cycle_timer_register_usec(avr, phase_us ? phase_us : frame_period_us, pixy_frame_tick, NULL);

  fprintf(out, "ready\n");
  fflush(out);

  static char line[4 * PIXY_FRAME_MAX + 4096];
  static uint8_t buf[2 * PIXY_FRAME_MAX + 2048];
  while (fgets(line, sizeof(line), stdin)) {
    char cmd[16], arg[sizeof(line)];
    unsigned long long t = 0;
    arg[0] = 0;
    int n = sscanf(line, "%15s %llu %s", cmd, &t, arg);
    if (n < 1) continue;
    if (!strcmp(cmd, "quit")) break;
    if (!strcmp(cmd, "run") && n >= 2) {
      run_until(t, n == 3 && !strcmp(arg, "stop"));
    } else if (!strcmp(cmd, "rx") && n == 3) {
      long len = parse_hex(arg, buf, sizeof(buf));
      if (len < 0) {
        fprintf(out, "error bad hex\n");
      } else {
        if (rxq_head == rxq_len) rxq_head = rxq_len = 0; /* all fed: reuse the queue */
        for (long i = 0; i < len; ++i) push_timed(&rxq, &rxq_len, &rxq_cap, t, buf[i]);
        fprintf(out, "ok %llu\n", (unsigned long long)now_us());
      }
      fflush(out);
    } else if (!strcmp(cmd, "pixy") && n == 3) {
      long len = parse_hex(arg, buf, PIXY_FRAME_MAX);
      if (changes_len == MAX_CHANGES && changes_head > 0) {
        /* Drop the changes already applied, so a long run never runs out of room. */
        memmove(changes, changes + changes_head, (changes_len - changes_head) * sizeof(*changes));
        changes_len -= changes_head;
        changes_head = 0;
      }
      if (len < 0 || changes_len == MAX_CHANGES ||
          (pixy2_mode && (len % P2_BLOCK_SIZE || len > 255))) {
        fprintf(out, "error bad pixy frame\n");
      } else {
        pixy_change_t *c = &changes[changes_len++];
        c->t_us = t;
        c->len = (uint16_t)len;
        memcpy(c->bytes, buf, (size_t)len);
        fprintf(out, "ok %llu\n", (unsigned long long)now_us());
      }
      fflush(out);
    } else {
      fprintf(out, "error unknown command\n");
      fflush(out);
    }
  }
  return 0;
}
