#include "pixy.h"

namespace wmsn {

namespace {
const uint8_t SPI_SYNC_BYTE = 0x5A;
}

PixyClient::PixyClient(SpiTransfer xfer)
    : xfer_(xfer),
      prev_(0),
      block_sync_(0),
      checksum_(0),
      frames_(0),
      checksum_errors_(0),
      count_(0),
      dropped_(0),
      work_count_(0),
      work_dropped_(0),
      nfields_(0),
      state_(SEEK),
      in_frame_(false),
      seen_camera_(false) {}

bool PixyClient::poll(uint8_t budget) {
  bool done = false;
  for (uint8_t i = 0; i < budget; ++i) {
    uint16_t w = static_cast<uint16_t>(xfer_(SPI_SYNC_BYTE) << 8);
    w = static_cast<uint16_t>(w | xfer_(0x00));
    if (feed_word(w)) done = true;
    // Idle words between frames: stop early and give the loop its time back.
    if (w == 0 && state_ == SEEK && prev_ == 0) break;
  }
  return done;
}

void PixyClient::start_frame() {
  in_frame_ = true;
  work_count_ = 0;
  work_dropped_ = 0;
}

void PixyClient::finish_frame() {
  if (!in_frame_) return;
  for (uint8_t i = 0; i < work_count_; ++i) blocks_[i] = work_[i];
  count_ = work_count_;
  dropped_ = work_dropped_;
  ++frames_;
  in_frame_ = false;
}

bool PixyClient::feed_word(uint16_t w) {
  const uint16_t before = frames_;
  if (w == SYNC || w == SYNC_CC) seen_camera_ = true;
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
      } else if (work_count_ < MAX_BLOCKS) {
        PixyBlock& b = work_[work_count_++];
        b.signature = fields_[0];
        b.x = fields_[1];
        b.y = fields_[2];
        b.width = fields_[3];
        b.height = fields_[4];
        b.angle = want == 6 ? static_cast<int16_t>(fields_[5]) : 0;
      } else if (work_dropped_ < 15) {
        ++work_dropped_;
      }
      state_ = BLOCK_SYNC;
      break;
    }
  }
  prev_ = w;
  return frames_ != before;
}

}  // namespace wmsn
