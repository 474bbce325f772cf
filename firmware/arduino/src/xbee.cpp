#include "xbee.h"

namespace wmsn {

uint8_t xbee_checksum(const uint8_t* data, size_t len) {
  uint8_t sum = 0;
  for (size_t i = 0; i < len; ++i) sum = static_cast<uint8_t>(sum + data[i]);
  return static_cast<uint8_t>(0xFF - sum);
}

XbeeTx::XbeeTx() : len_(0), pos_(0), escape_pending_(false) {}

bool XbeeTx::transmit_to_coordinator(uint8_t frame_id, uint8_t options, const uint8_t* rf,
                                     uint8_t rf_len) {
  const uint8_t header = 14;  // type, frame id, dest64 (8), dest16 (2), radius, options
  if (!idle() || rf_len > MAX_DATA - header) return false;
  const uint8_t n = static_cast<uint8_t>(header + rf_len);
  uint8_t* d = buf_ + 3;
  d[0] = XBEE_TX_REQUEST;
  d[1] = frame_id;
  for (uint8_t i = 0; i < 8; ++i) d[2 + i] = 0x00;  // 64-bit address 0: the coordinator
  d[10] = 0xFF;
  d[11] = 0xFE;  // 16-bit address unknown
  d[12] = 0x00;  // broadcast radius: maximum hops
  d[13] = options;
  for (uint8_t i = 0; i < rf_len; ++i) d[header + i] = rf[i];
  buf_[0] = XBEE_START;
  buf_[1] = 0;
  buf_[2] = n;
  buf_[3 + n] = xbee_checksum(d, n);
  len_ = static_cast<uint8_t>(n + 4);
  pos_ = 0;
  escape_pending_ = false;
  return true;
}

uint8_t XbeeTx::pump(uint8_t* out, uint8_t room) {
  uint8_t w = 0;
  while (w < room && pos_ < len_) {
    const uint8_t b = buf_[pos_];
    if (pos_ > 0 && xbee_needs_escape(b)) {
      if (!escape_pending_) {
        out[w++] = XBEE_ESCAPE;
        escape_pending_ = true;
        continue;
      }
      out[w++] = static_cast<uint8_t>(b ^ XBEE_ESCAPE_XOR);
      escape_pending_ = false;
    } else {
      out[w++] = b;
    }
    ++pos_;
  }
  return w;
}

bool xbee_parse_rx_packet(const XbeeFrame& f, XbeeRxPacket* out) {
  if (f.type != XBEE_RX_PACKET || f.len < 11) return false;
  out->src64 = f.data;
  out->src16 = static_cast<uint16_t>((f.data[8] << 8) | f.data[9]);
  out->options = f.data[10];
  out->rf = f.data + 11;
  out->rf_len = static_cast<uint8_t>(f.len - 11);
  return true;
}

bool xbee_parse_tx_status(const XbeeFrame& f, XbeeTxStatus* out) {
  if (f.type != XBEE_TX_STATUS || f.len != 6) return false;
  out->frame_id = f.data[0];
  out->dest16 = static_cast<uint16_t>((f.data[1] << 8) | f.data[2]);
  out->retries = f.data[3];
  out->delivery = f.data[4];
  out->discovery = f.data[5];
  return true;
}

bool xbee_parse_modem_status(const XbeeFrame& f, uint8_t* status) {
  if (f.type != XBEE_MODEM_STATUS || f.len != 1) return false;
  *status = f.data[0];
  return true;
}

XbeeRx::XbeeRx()
    : want_(0),
      got_(0),
      sum_(0),
      state_(WAIT_START),
      escaped_(false),
      oversize_frame_(false),
      checksum_errors_(0),
      oversize_(0),
      resyncs_(0) {}

bool XbeeRx::feed(uint8_t b, XbeeFrame* frame) {
  if (b == XBEE_START) {
    // In AP=2 a raw 0x7E is always a start delimiter: anything half-read is abandoned.
    if (state_ != WAIT_START) ++resyncs_;
    state_ = LEN_HI;
    escaped_ = false;
    return false;
  }
  if (state_ == WAIT_START) return false;
  if (b == XBEE_ESCAPE) {
    escaped_ = true;
    return false;
  }
  if (escaped_) {
    b = static_cast<uint8_t>(b ^ XBEE_ESCAPE_XOR);
    escaped_ = false;
  }
  switch (state_) {
    case LEN_HI:
      want_ = static_cast<uint16_t>(b << 8);
      state_ = LEN_LO;
      return false;
    case LEN_LO:
      want_ = static_cast<uint16_t>(want_ | b);
      got_ = 0;
      sum_ = 0;
      oversize_frame_ = want_ > MAX_DATA;
      if (want_ == 0) {
        state_ = WAIT_START;
        return false;
      }
      state_ = DATA;
      return false;
    case DATA:
      // An oversize frame is still read through to its checksum, just not stored.
      if (!oversize_frame_) buf_[got_] = b;
      sum_ = static_cast<uint8_t>(sum_ + b);
      if (++got_ >= want_) state_ = CHECKSUM;
      return false;
    case CHECKSUM:
      state_ = WAIT_START;
      if (oversize_frame_) {
        ++oversize_;
        return false;
      }
      if (static_cast<uint8_t>(sum_ + b) != 0xFF) {
        ++checksum_errors_;
        return false;
      }
      frame->type = buf_[0];
      frame->data = buf_ + 1;
      frame->len = static_cast<uint8_t>(got_ - 1);
      return true;
    case WAIT_START:
      break;
  }
  return false;
}

}  // namespace wmsn
