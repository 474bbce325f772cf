// XBee API framing for the camera node, AP=2 (escaped), with no Arduino dependency.
//
// What it is for: the node talks to its XBee S2 over the one hardware UART. Outgoing frames
// (0x10 Transmit Request to the coordinator) are built into a small unescaped buffer and then
// pumped out a few bytes at a time, escaping on the fly, so the main loop never blocks on the
// 64-byte Serial TX buffer. Incoming bytes go through a byte-at-a-time state machine that
// unescapes, checks length and checksum and hands complete frames to the caller.
//
// Guarantees: the start delimiter is never escaped; length, frame data and checksum are
// (Digi XBee Zigbee user guide, "API escaped operating mode"; protocol/SPEC.md 1: libraries
// that forget the length or checksum break on 0x7D/0x7E/0x11/0x13).
// A raw 0x7E always starts a new frame, so the parser resynchronises after garbage or a lost
// byte. A frame longer than the parser buffer is dropped and counted, never overflows.
// What it does not do: AP=1, retries, AT command handling.
#ifndef WMSN_XBEE_H
#define WMSN_XBEE_H

#include <stddef.h>
#include <stdint.h>

namespace wmsn {

enum : uint8_t {
  XBEE_START = 0x7E,
  XBEE_ESCAPE = 0x7D,
  XBEE_XON = 0x11,
  XBEE_XOFF = 0x13,
  XBEE_ESCAPE_XOR = 0x20,
  XBEE_TX_REQUEST = 0x10,
  XBEE_MODEM_STATUS = 0x8A,
  XBEE_TX_STATUS = 0x8B,
  XBEE_RX_PACKET = 0x90,
};

inline bool xbee_needs_escape(uint8_t b) {
  return b == XBEE_START || b == XBEE_ESCAPE || b == XBEE_XON || b == XBEE_XOFF;
}

// Sum of frame data subtracted from 0xFF (Digi XBee Zigbee user guide, "API frame format").
uint8_t xbee_checksum(const uint8_t* data, size_t len);

// One outgoing frame at a time, stored unescaped and escaped while it is pumped out.
class XbeeTx {
 public:
  // Largest frame data (type byte .. last RF byte) a frame may hold.
  static const uint8_t MAX_DATA = 100;

  XbeeTx();
  bool idle() const { return pos_ >= len_; }

  // Queue a 0x10 Transmit Request to the coordinator (dest64 = 0, dest16 = 0xFFFE).
  // Returns false, queueing nothing, if a frame is still going out or rf is too long.
  bool transmit_to_coordinator(uint8_t frame_id, uint8_t options, const uint8_t* rf, uint8_t rf_len);

  // Write up to `room` escaped bytes into out; returns how many were written.
  uint8_t pump(uint8_t* out, uint8_t room);

 private:
  uint8_t buf_[MAX_DATA + 4];  // 7E, length (2), frame data, checksum
  uint8_t len_;
  uint8_t pos_;
  bool escape_pending_;
};

// Decoded view of the frames the node acts on; pointers point into the parser's buffer and
// stay valid until the next byte is fed.
struct XbeeFrame {
  uint8_t type;
  const uint8_t* data;  // frame data after the type byte
  uint8_t len;          // length of data
};

struct XbeeRxPacket {  // 0x90, AO=0
  const uint8_t* src64;  // 8 bytes
  uint16_t src16;
  uint8_t options;
  const uint8_t* rf;
  uint8_t rf_len;
};

struct XbeeTxStatus {  // 0x8B
  uint8_t frame_id;
  uint16_t dest16;
  uint8_t retries;
  uint8_t delivery;
  uint8_t discovery;
};

bool xbee_parse_rx_packet(const XbeeFrame& f, XbeeRxPacket* out);
bool xbee_parse_tx_status(const XbeeFrame& f, XbeeTxStatus* out);
bool xbee_parse_modem_status(const XbeeFrame& f, uint8_t* status);

class XbeeRx {
 public:
  static const uint8_t MAX_DATA = 100;

  XbeeRx();
  // Feed one byte from the UART; returns true when a complete, valid frame is in *frame.
  bool feed(uint8_t b, XbeeFrame* frame);

  uint16_t checksum_errors() const { return checksum_errors_; }
  uint16_t oversize_frames() const { return oversize_; }
  uint16_t resyncs() const { return resyncs_; }

 private:
  enum State : uint8_t { WAIT_START, LEN_HI, LEN_LO, DATA, CHECKSUM };
  uint8_t buf_[MAX_DATA];
  uint16_t want_;
  uint16_t got_;
  uint8_t sum_;
  State state_;
  bool escaped_;
  bool oversize_frame_;
  uint16_t checksum_errors_;
  uint16_t oversize_;
  uint16_t resyncs_;
};

}  // namespace wmsn

#endif
