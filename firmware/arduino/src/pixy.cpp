#include "pixy.h"

namespace wmsn {

namespace {
const uint8_t SPI_SYNC_BYTE = 0x5A;  // CMUcam5: first byte of every polled word
// Pixy2 serial protocol (little-endian): request sync ae c1, checksummed answer sync af c1.
const uint8_t P2_REQUEST_SYNC0 = 0xAE;
const uint8_t P2_ANSWER_SYNC0 = 0xAF;
const uint8_t P2_SYNC1 = 0xC1;
const uint8_t P2_ERROR = 0x03;
const uint8_t P2_VERSION_REQUEST = 0x0E;
const uint8_t P2_VERSION = 0x0F;
const uint8_t P2_VERSION_SIZE = 16;
const uint8_t P2_BLOCKS_REQUEST = 0x20;
const uint8_t P2_BLOCKS = 0x21;
const uint8_t P2_BLOCK_SIZE = 14;
const int8_t P2_RESULT_BUSY = -2;
const uint8_t P2_IDLE_BYTES = 4;  // zero bytes in a row before the answer: give the loop back
}  // namespace

PixyClient::PixyClient(SpiTransfer xfer, SpiSetup setup)
    : xfer_(xfer),
      setup_(setup),
      prev_(0),
      block_sync_(0),
      checksum_(0),
      frames_(0),
      checksum_errors_(0),
      busy_(0),
      p2_sum_(0),
      p2_pos_(0),
      p2_rec_(0),
      p2_prev_(0),
      p2_error_(0),
      request_ms_(0),
      probe_ms_(0),
      unanswered_(0),
      quiet_(0),
      count_(0),
      dropped_(0),
      work_count_(0),
      work_dropped_(0),
      marker_count_(0),
      work_marker_count_(0),
      nfields_(0),
      type_(WMSN_PIXY_NONE),
      state_(SEEK),
      p2_(P2_IDLE),
      in_frame_(false),
      probed_(false),
      spi_pixy2_(false) {}

uint16_t PixyClient::read_word(uint8_t first_out, uint8_t second_out) {
  uint16_t w = static_cast<uint16_t>(xfer_(first_out) << 8);
  return static_cast<uint16_t>(w | xfer_(second_out));
}

void PixyClient::setup_spi(bool pixy2) {
  if (spi_pixy2_ == pixy2) return;
  spi_pixy2_ = pixy2;
  if (setup_) setup_(pixy2 ? WMSN_PIXY_PIXY2 : WMSN_PIXY_CMUCAM5);
}

void PixyClient::set_type(uint8_t type) {
  type_ = type;
  unanswered_ = 0;
  quiet_ = 0;
  if (type == WMSN_PIXY_CMUCAM5) {
    p2_ = P2_IDLE;  // no more probes while it sends frames
    setup_spi(false);
  }
}

void PixyClient::lose_camera() {
  type_ = WMSN_PIXY_NONE;
  p2_ = P2_IDLE;
  probed_ = false;  // probe at once
  unanswered_ = 0;
}

void PixyClient::expect_pixy2_answer() {
  p2_ = P2_SYNC;
  p2_prev_ = 0;
}

bool PixyClient::poll(uint8_t budget, uint32_t now_ms) {
  const uint8_t now8 = static_cast<uint8_t>(now_ms);
  if (type_ == WMSN_PIXY_PIXY2) return poll_pixy2(budget, now8);
  return poll_cmucam5(budget, now8);
}

bool PixyClient::poll_cmucam5(uint8_t budget, uint8_t now8) {
  bool done = false;
  uint8_t i = 0;
  if (p2_ != P2_IDLE && static_cast<uint8_t>(now8 - request_ms_) >= ANSWER_MS) p2_ = P2_IDLE;
  const bool period = !probed_ || static_cast<uint8_t>(now8 - probe_ms_) >= PROBE_PERIOD_MS;
  if (period && type_ == WMSN_PIXY_CMUCAM5 && quiet_ < QUIET_PERIODS) {
    probe_ms_ = now8;  // a CMUcam5 that sends frames is not probed; count its quiet periods
    ++quiet_;
  } else if (period && p2_ == P2_IDLE && budget >= 2) {
    // Probe for a Pixy2: getVersion (ae c1 0e 00) in place of two poll words. What comes back
    // meanwhile is a CMUcam5's stream (a Pixy2 answers only after the request), so it goes on
    // to the word parser like any polled word.
    setup_spi(true);
    probed_ = true;
    probe_ms_ = now8;
    request_ms_ = now8;
    const uint16_t w1 = read_word(P2_REQUEST_SYNC0, P2_SYNC1);
    const uint16_t w2 = read_word(P2_VERSION_REQUEST, 0x00);
    expect_pixy2_answer();
    if (feed_word(w1)) done = true;
    if (feed_word(w2)) done = true;
    i = 2;
  }
  for (; i < budget; ++i) {
    const bool probing = p2_ != P2_IDLE;
    const uint16_t w = read_word(SPI_SYNC_BYTE, 0x00);
    if (feed_word(w)) done = true;
    if (probing) {
      feed_pixy2_byte(static_cast<uint8_t>(w >> 8));
      feed_pixy2_byte(static_cast<uint8_t>(w));
      if (type_ == WMSN_PIXY_PIXY2) return done;
    }
    // Idle words between frames: stop early and give the loop its time back (an SPI slave
    // waits for the clock, so a Pixy2 answer not yet read is read on the next call).
    if (w == 0 && state_ == SEEK && prev_ == 0) break;
  }
  if (p2_ == P2_IDLE && type_ != WMSN_PIXY_PIXY2) setup_spi(false);
  return done;
}

bool PixyClient::poll_pixy2(uint8_t budget, uint8_t now8) {
  if (p2_ != P2_IDLE && static_cast<uint8_t>(now8 - request_ms_) >= ANSWER_MS) {
    if (p2_ != P2_SYNC) {
      ++checksum_errors_;  // an answer cut short
    } else if (++unanswered_ >= LOST_REQUESTS) {
      lose_camera();  // not a byte of answer for LOST_REQUESTS requests: detect again
      return false;
    }
    p2_ = P2_IDLE;
  }
  if (p2_ == P2_IDLE) {
    if (now8 == request_ms_) return false;  // at most one request a millisecond
    // getBlocks: every signature (sigmap 0xff), up to 255 blocks, so that the blocks past
    // MAX_BLOCKS are counted in dropped() as a CMUcam5's are.
    const uint8_t request[6] = {P2_REQUEST_SYNC0, P2_SYNC1, P2_BLOCKS_REQUEST, 2, 0xFF, 0xFF};
    for (uint8_t i = 0; i < sizeof(request); ++i) xfer_(request[i]);
    request_ms_ = now8;
    expect_pixy2_answer();
  }
  uint8_t zeros = 0;
  for (uint16_t i = 0; i < 2u * budget; ++i) {
    const uint8_t b = xfer_(0x00);
    if (feed_pixy2_byte(b)) return true;
    if (p2_ == P2_IDLE) return false;  // a complete answer that was no frame (busy, error)
    if (p2_ == P2_SYNC && b == 0) {
      if (++zeros >= P2_IDLE_BYTES) return false;
    } else {
      zeros = 0;
    }
  }
  return false;
}

void PixyClient::keep_block(int16_t angle) {
  if (fields_[0] == WMSN_MARKER_SIGNATURE) {
    // A node marker (SPEC.md 5.5): kept apart, never a detection, never counted as dropped.
    if (work_marker_count_ < MAX_MARKERS) {
      PixyBlock& m = work_markers_[work_marker_count_++];
      m.signature = fields_[0];
      m.x = fields_[1];
      m.y = fields_[2];
      m.width = fields_[3];
      m.height = fields_[4];
      m.angle = angle;
    }
  } else if (work_count_ < MAX_BLOCKS) {
    PixyBlock& k = work_[work_count_++];
    k.signature = fields_[0];
    k.x = fields_[1];
    k.y = fields_[2];
    k.width = fields_[3];
    k.height = fields_[4];
    k.angle = angle;
  } else if (work_dropped_ < 15) {
    ++work_dropped_;
  }
}

void PixyClient::pixy2_record_byte(uint8_t b) {
  // Bytes 0..11 of a block record are six little-endian words: sig, x, y, w, h, angle; 12 and
  // 13 (tracking index, age) are not kept.
  if (p2_rec_ < 12) {
    uint16_t& f = fields_[p2_rec_ >> 1];
    f = (p2_rec_ & 1) ? static_cast<uint16_t>(f | (b << 8)) : b;
  }
  if (++p2_rec_ < P2_BLOCK_SIZE) return;
  p2_rec_ = 0;
  keep_block(static_cast<int16_t>(fields_[5]));
}

bool PixyClient::feed_pixy2_byte(uint8_t b) {
  switch (p2_) {
    case P2_IDLE:
      return false;  // nothing asked: not an answer
    case P2_SYNC:
      if (p2_prev_ == P2_ANSWER_SYNC0 && b == P2_SYNC1) {
        p2_ = P2_HEADER;
        p2_pos_ = 0;
        unanswered_ = 0;
      }
      p2_prev_ = b;
      return false;
    case P2_HEADER:
      p2_head_[p2_pos_++] = b;
      if (p2_pos_ < sizeof(p2_head_)) return false;
      p2_pos_ = 0;
      p2_rec_ = 0;
      p2_sum_ = 0;
      work_count_ = 0;
      work_dropped_ = 0;
      work_marker_count_ = 0;
      if (p2_head_[1] == 0) return end_pixy2_answer();
      p2_ = P2_PAYLOAD;
      return false;
    case P2_PAYLOAD:
      p2_sum_ = static_cast<uint16_t>(p2_sum_ + b);
      if (p2_pos_ == 0) p2_error_ = b;
      if (p2_head_[0] == P2_BLOCKS && type_ == WMSN_PIXY_PIXY2) pixy2_record_byte(b);
      if (++p2_pos_ < p2_head_[1]) return false;
      return end_pixy2_answer();
  }
  return false;
}

bool PixyClient::end_pixy2_answer() {
  p2_ = P2_IDLE;
  const uint8_t type = p2_head_[0];
  const uint8_t len = p2_head_[1];
  const uint16_t want = static_cast<uint16_t>(p2_head_[2] | (p2_head_[3] << 8));
  if (p2_sum_ != want) {
    // While probing, a CMUcam5 stream can hold "af c1" by chance: not an error of a Pixy2.
    if (type_ == WMSN_PIXY_PIXY2) ++checksum_errors_;
    return false;
  }
  if (type == P2_VERSION) {
    if (len == P2_VERSION_SIZE && type_ != WMSN_PIXY_PIXY2) set_type(WMSN_PIXY_PIXY2);
    return false;
  }
  if (type == P2_ERROR) {
    if (len >= 1 && static_cast<int8_t>(p2_error_) == P2_RESULT_BUSY) ++busy_;
    return false;
  }
  if (type != P2_BLOCKS || type_ != WMSN_PIXY_PIXY2) return false;
  if (p2_rec_ != 0) {  // the length is not whole blocks
    ++checksum_errors_;
    return false;
  }
  in_frame_ = true;
  finish_frame();
  return true;
}

void PixyClient::start_frame() {
  if (type_ == WMSN_PIXY_NONE) set_type(WMSN_PIXY_CMUCAM5);
  quiet_ = 0;
  in_frame_ = true;
  work_count_ = 0;
  work_dropped_ = 0;
  work_marker_count_ = 0;
}

void PixyClient::finish_frame() {
  if (!in_frame_) return;
  for (uint8_t i = 0; i < work_count_; ++i) blocks_[i] = work_[i];
  count_ = work_count_;
  dropped_ = work_dropped_;
  for (uint8_t i = 0; i < work_marker_count_; ++i) markers_[i] = work_markers_[i];
  marker_count_ = work_marker_count_;
  ++frames_;
  in_frame_ = false;
}

bool PixyClient::feed_word(uint16_t w) {
  const uint16_t before = frames_;
  switch (state_) {
    case SEEK:
      // Frame start: aa55 followed by the first block's sync word.
      if (prev_ == SYNC && (w == SYNC || w == SYNC_CC)) {
        start_frame();
        block_sync_ = w;
        state_ = CHECKSUM;
      }
      break;
    case BLOCK_SYNC:
      if (w == SYNC || w == SYNC_CC) {
        block_sync_ = w;
        state_ = CHECKSUM;
      } else {
        // Idle (0) or anything else ends the frame.
        finish_frame();
        state_ = SEEK;
      }
      break;
    case CHECKSUM:
      if (w == SYNC || w == SYNC_CC) {
        // "aa55 aa5x" where a checksum was due: the previous word started a new frame.
        finish_frame();
        start_frame();
        block_sync_ = w;
      } else if (w == 0) {
        finish_frame();
        state_ = SEEK;
      } else {
        checksum_ = w;
        nfields_ = 0;
        state_ = FIELDS;
      }
      break;
    case FIELDS: {
      fields_[nfields_++] = w;
      const uint8_t want = block_sync_ == SYNC_CC ? 6 : 5;
      if (nfields_ < want) break;
      uint16_t sum = 0;
      for (uint8_t i = 0; i < want; ++i) sum = static_cast<uint16_t>(sum + fields_[i]);
      if (sum != checksum_) {
        ++checksum_errors_;
      } else {
        keep_block(want == 6 ? static_cast<int16_t>(fields_[5]) : 0);
      }
      state_ = BLOCK_SYNC;
      break;
    }
  }
  prev_ = w;
  return frames_ != before;
}

}  // namespace wmsn
