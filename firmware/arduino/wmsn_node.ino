// Camera node sketch: Arduino UNO + PIXY (CMUcam5 or Pixy2, found at boot) on ICSP + XBee S2 (AP=2) on the UART.
// A thin shell around src/node.cpp: it wires SPI, Serial, millis() and the watchdog to the
// plain C++ logic and does nothing else. Nothing may print to Serial: the UART carries the
// XBee API stream. The node id comes from EEPROM byte 0 (1..254), else WMSN_NODE_ID; the
// camera's focal length for node markers from bytes 1-2.
#include <SPI.h>
#include <avr/eeprom.h>
#include <avr/wdt.h>

#include "src/node.h"

#ifndef WMSN_NODE_ID
#define WMSN_NODE_ID 1
#endif
#ifndef WMSN_BAUD
#define WMSN_BAUD 115200  // SPEC.md section 1; set the XBee's BD to match
#endif

// MCUSR must be read and cleared, and the watchdog stopped, before anything else runs: after a
// watchdog reset the watchdog stays armed at its shortest timeout and would reset the board
// again during the C runtime start-up.
uint8_t reset_cause __attribute__((section(".noinit")));
void early_init() __attribute__((naked, used, section(".init3")));
void early_init() {
  reset_cause = MCUSR;
  MCUSR = 0;
  wdt_disable();
}

static uint32_t hal_millis() { return millis(); }
static int16_t hal_uart_read() { return static_cast<int16_t>(Serial.read()); }
static uint8_t hal_uart_room() {
  const int room = Serial.availableForWrite();
  return static_cast<uint8_t>(room > 255 ? 255 : room);
}
static void hal_uart_write(uint8_t b) { Serial.write(b); }
static uint8_t hal_spi(uint8_t out) { return SPI.transfer(out); }
// CMUcam5: SPI mode 0 at 1 MHz (its Arduino library); Pixy2: mode 1 at 2 MHz (the Pixy2
// Arduino library's ICSP link). MSB first, no slave select, for both.
static void hal_spi_setup(uint8_t pixy_type) {
  SPI.endTransaction();
  if (pixy_type == WMSN_PIXY_PIXY2)
    SPI.beginTransaction(SPISettings(2000000, MSBFIRST, SPI_MODE1));
  else
    SPI.beginTransaction(SPISettings(1000000, MSBFIRST, SPI_MODE0));
}
extern char* __brkval;
extern char __heap_start;
static uint16_t hal_free_ram() {
  char top;
  const char* heap_end = __brkval ? __brkval : &__heap_start;
  return static_cast<uint16_t>(&top - heap_end);
}

static const wmsn::NodeHal hal = {hal_millis, hal_uart_read, hal_uart_room, hal_uart_write,
                                  hal_spi, hal_free_ram, hal_spi_setup};

static uint8_t node_id() {
  const uint8_t id = eeprom_read_byte(reinterpret_cast<const uint8_t*>(0));
  return (id >= 1 && id <= 254) ? id : WMSN_NODE_ID;
}

// The camera's focal length in 0.1 px for node-marker ranges (SPEC.md 5.5): EEPROM bytes 1-2,
// big-endian; erased (0xFFFF) or 0 means the CMUcam5 lens' nominal WMSN_DEFAULT_FOCAL_DPX.
static uint16_t focal_dpx() {
  const uint16_t f = static_cast<uint16_t>(
      (eeprom_read_byte(reinterpret_cast<const uint8_t*>(1)) << 8) |
      eeprom_read_byte(reinterpret_cast<const uint8_t*>(2)));
  return (f == 0 || f == 0xFFFF) ? WMSN_DEFAULT_FOCAL_DPX : f;
}

// Constructed before setup(): it only reads millis() (0 then) and the EEPROM settings.
static wmsn::Node node(hal, node_id(), reset_cause, focal_dpx());

void setup() {
  Serial.begin(WMSN_BAUD);
  SPI.begin();
  // PIXY (CMUcam5): SPI mode 0, 1 MHz (SPI_CLOCK_DIV16), MSB first; no slave select
  // (the CMUcam5 Pixy "Porting Guide"). The PIXY client switches to hal_spi_setup's Pixy2 settings while it
  // probes for a Pixy2, and for good once it has found one.
  SPI.beginTransaction(SPISettings(1000000, MSBFIRST, SPI_MODE0));
  wdt_enable(WDTO_1S);
}

void loop() {
  node.loop();
  wdt_reset();
}
