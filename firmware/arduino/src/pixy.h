// PIXY (CMUcam5) block client over SPI, sized for the ATmega328P, no Arduino dependency.
//
// What it is for: the node polls the camera from its main loop and keeps the blocks of the
// latest complete frame. The camera streams 16-bit words (MSB first over SPI); the master
// clocks each word out with 0x5A then 0x00 (REFERENCE.md). A frame starts with an extra sync
// word (aa55 followed by aa55 or aa56); each block is sync, checksum, signature, x, y, width,
// height, plus angle for colour-code blocks (aa56); the checksum is the 16-bit sum of the words
// after it. An idle camera sends 0x0000.
//
// Guarantees: at most MAX_BLOCKS blocks are kept per frame (the camera sends the largest first,
// so the ones kept are the largest); the rest are counted in dropped(). A block whose checksum
// fails is counted and discarded, never kept. Each poll() reads at most `budget` words, so the
// loop stays responsive whatever the camera sends. Nothing is ever written to the UART.
// Not done: Pixy2 (its request/response protocol); pixy_type reports CMUcam5 only.
#ifndef WMSN_PIXY_H
#define WMSN_PIXY_H

#include <stdint.h>

#include "wmsn_protocol.h"

namespace wmsn {

struct PixyBlock {
  uint16_t signature;
  uint16_t x;
  uint16_t y;
  uint16_t width;
  uint16_t height;
  int16_t angle;  // degrees, colour-code blocks only (0 otherwise)
};

// Exchanges one byte on SPI: sends `out`, returns the byte clocked in.
typedef uint8_t (*SpiTransfer)(uint8_t out);

class PixyClient {
 public:
  static const uint8_t MAX_BLOCKS = WMSN_BLOCKS_PER_KEYFRAME;
  static const uint16_t SYNC = 0xAA55;
  static const uint16_t SYNC_CC = 0xAA56;

  explicit PixyClient(SpiTransfer xfer);

  // Read up to `budget` words; returns true if a frame was completed during this call.
  bool poll(uint8_t budget);

  // Feed one word as read from the camera (poll() calls it; the host tests call it directly).
  // Returns true when the word completed a frame.
  bool feed_word(uint16_t w);

  // The latest complete frame.
  uint8_t count() const { return count_; }
  uint8_t dropped() const { return dropped_; }
  const PixyBlock& block(uint8_t i) const { return blocks_[i]; }

  uint16_t frames() const { return frames_; }
  uint16_t checksum_errors() const { return checksum_errors_; }
  // True once the camera has sent a sync word: something is on the bus.
  bool seen_camera() const { return seen_camera_; }

 private:
  enum State : uint8_t { SEEK, BLOCK_SYNC, CHECKSUM, FIELDS };
  void start_frame();
  void finish_frame();

  SpiTransfer xfer_;
  PixyBlock blocks_[MAX_BLOCKS];  // latest complete frame
  PixyBlock work_[MAX_BLOCKS];    // frame being read
  uint16_t fields_[6];
  uint16_t prev_;
  uint16_t block_sync_;
  uint16_t checksum_;
  uint16_t frames_;
  uint16_t checksum_errors_;
  uint8_t count_;
  uint8_t dropped_;
  uint8_t work_count_;
  uint8_t work_dropped_;
  uint8_t nfields_;
  State state_;
  bool in_frame_;
  bool seen_camera_;
};

}  // namespace wmsn

#endif
