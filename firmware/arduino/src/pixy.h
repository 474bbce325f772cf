// PIXY block client over SPI, CMUcam5 and Pixy2, sized for the ATmega328P, no Arduino dependency.
//
// What it is for: the node polls the camera from its main loop and keeps the blocks of the
// latest complete frame, whichever of the two cameras is on the ICSP header.
//
// Detection (at boot, until one of the two is recognised): a CMUcam5 streams its frames without
// being asked, so its first frame start (aa55 followed by aa55 or aa56) makes it a CMUcam5. A
// Pixy2 is silent until asked, so every PROBE_PERIOD_MS the client sends a Pixy2 getVersion
// request (ae c1 0e 00) in place of the CMUcam5 poll bytes and watches the next ANSWER_MS for a
// checksummed version answer (af c1 0f 16 ...): that makes it a Pixy2. A Pixy2 still booting
// answers "busy" (or nothing) and is asked again at the next probe. The words read during a
// probe still go to the CMUcam5 parser, so a CMUcam5's frames are not lost to it.
//
// CMUcam5: 16-bit words, MSB first over SPI; the master clocks each word out with 0x5A then
// 0x00 (the CMUcam5 Pixy "Porting Guide"). A frame starts with an extra sync word; each block is sync, checksum,
// signature, x, y, width, height, plus angle for colour-code blocks (aa56); the checksum is the
// 16-bit sum of the words after it. An idle camera sends 0x0000.
// Pixy2: request/response (Pixy2 serial protocol reference), little-endian. The client asks
// getBlocks (ae c1 20 02 ff ff: every signature, up to 255 blocks) at most once a millisecond;
// the answer is 0x21 with 14-byte blocks (sig, x, y, w, h, angle, index, age) for a new frame,
// or error 0x03 "busy" when no frame is new since the last request. The checksum is the 16-bit
// sum of the payload bytes. Coordinates are kept as the Pixy2 gives them (x 0..315, y 0..207).
//
// Guarantees: at most MAX_BLOCKS blocks are kept per frame (the first ones the camera sends);
// the rest are counted in dropped() (saturating at 15). Node-marker blocks (signature
// WMSN_MARKER_SIGNATURE) are kept apart, at most MAX_MARKERS, and are neither. A CMUcam5 block or a Pixy2 answer whose
// checksum fails, a Pixy2 answer cut short (no byte for ANSWER_MS) or whose length is not whole
// blocks is counted in checksum_errors() and discarded, never kept. Each poll() moves at most
// 2 * `budget` bytes, so the loop stays responsive whatever the camera sends. Nothing is ever
// written to the UART.
//
// Lost and swapped cameras: a Pixy2 that leaves LOST_REQUESTS requests in a row without a byte
// of answer is gone (unplugged, or a CMUcam5 put in its place, which never answers a request):
// the type goes back to none and detection starts over. A CMUcam5 cannot be told apart from
// an idle one (both send only idle words), so its type stays; but after QUIET_PERIODS probe
// periods without a frame the client probes for a Pixy2 again, every PROBE_PERIOD_MS, until a
// frame comes, and a Pixy2 that answers replaces it.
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
// Sets the SPI bus up for a camera type (WMSN_PIXY_CMUCAM5 or WMSN_PIXY_PIXY2); may be null.
typedef void (*SpiSetup)(uint8_t pixy_type);

class PixyClient {
 public:
  static const uint8_t MAX_BLOCKS = WMSN_BLOCKS_PER_KEYFRAME;
  static const uint8_t MAX_MARKERS = WMSN_MARKERS_PER_FRAME;
  static const uint16_t SYNC = 0xAA55;
  static const uint16_t SYNC_CC = 0xAA56;
  static const uint8_t PROBE_PERIOD_MS = 50;  // getVersion while the camera type is unknown
  static const uint8_t ANSWER_MS = 10;        // a Pixy2 answer must be complete by then
  static const uint8_t LOST_REQUESTS = 25;    // Pixy2 requests unanswered in a row: gone
  static const uint8_t QUIET_PERIODS = 20;    // CMUcam5 probe periods without a frame (1 s)

  explicit PixyClient(SpiTransfer xfer, SpiSetup setup = 0);

  // Exchange up to 2 * `budget` bytes; returns true if a frame was completed during this call.
  bool poll(uint8_t budget, uint32_t now_ms);

  // Feed one CMUcam5 word as read from the camera (poll() calls it; the host tests call it
  // directly). Returns true when the word completed a frame.
  bool feed_word(uint16_t w);
  // Feed one byte of a Pixy2 answer. Returns true when it completed a blocks answer (a frame).
  bool feed_pixy2_byte(uint8_t b);
  // Start waiting for a Pixy2 answer (after a request has been sent).
  void expect_pixy2_answer();

  // The latest complete frame.
  uint8_t count() const { return count_; }
  uint8_t dropped() const { return dropped_; }
  const PixyBlock& block(uint8_t i) const { return blocks_[i]; }
  // Node markers of the latest complete frame (SPEC.md 5.5): blocks of WMSN_MARKER_SIGNATURE,
  // kept apart from count()/block() (they are not detections) and never counted in dropped();
  // at most MAX_MARKERS, the first the camera sends (the largest), the rest ignored.
  uint8_t marker_count() const { return marker_count_; }
  const PixyBlock& marker(uint8_t i) const { return markers_[i]; }

  uint16_t frames() const { return frames_; }
  uint16_t checksum_errors() const { return checksum_errors_; }
  uint16_t busy_answers() const { return busy_; }
  // WMSN_PIXY_NONE until the camera is recognised, then WMSN_PIXY_CMUCAM5 or WMSN_PIXY_PIXY2.
  uint8_t camera_type() const { return type_; }

 private:
  enum State : uint8_t { SEEK, BLOCK_SYNC, CHECKSUM, FIELDS };
  enum P2State : uint8_t { P2_IDLE, P2_SYNC, P2_HEADER, P2_PAYLOAD };
  void start_frame();
  void finish_frame();
  void set_type(uint8_t type);
  uint16_t read_word(uint8_t first_out, uint8_t second_out);
  void setup_spi(bool pixy2);
  bool poll_cmucam5(uint8_t budget, uint8_t now8);
  bool poll_pixy2(uint8_t budget, uint8_t now8);
  bool end_pixy2_answer();
  void lose_camera();
  void pixy2_record_byte(uint8_t b);
  // fields_ (sig, x, y, w, h) as a block of the frame being read, or one more dropped.
  void keep_block(int16_t angle);

  SpiTransfer xfer_;
  SpiSetup setup_;
  PixyBlock blocks_[MAX_BLOCKS];  // latest complete frame
  PixyBlock work_[MAX_BLOCKS];    // frame being read
  PixyBlock markers_[MAX_MARKERS];       // node markers of the latest complete frame
  PixyBlock work_markers_[MAX_MARKERS];  // node markers of the frame being read
  uint16_t fields_[6];            // CMUcam5 block fields; a Pixy2 block record's first 12 bytes
  uint16_t prev_;
  uint16_t block_sync_;
  uint16_t checksum_;
  uint16_t frames_;
  uint16_t checksum_errors_;
  uint16_t busy_;
  uint16_t p2_sum_;
  uint8_t p2_head_[4];  // type, length, checksum (little-endian)
  uint8_t p2_pos_;      // bytes of the header or payload read so far
  uint8_t p2_rec_;      // byte of the current 14-byte block record
  uint8_t p2_prev_;     // previous byte while seeking the af c1 sync
  uint8_t p2_error_;    // first payload byte (an error answer's result)
  uint8_t request_ms_;  // low byte of millis() when the last Pixy2 request went out
  uint8_t probe_ms_;    // low byte of millis() at the last probe (or quiet period)
  uint8_t unanswered_;  // Pixy2 requests in a row without a byte of answer
  uint8_t quiet_;       // CMUcam5 probe periods without a frame, saturating at QUIET_PERIODS
  uint8_t count_;
  uint8_t dropped_;
  uint8_t work_count_;
  uint8_t work_dropped_;
  uint8_t marker_count_;
  uint8_t work_marker_count_;
  uint8_t nfields_;
  uint8_t type_;
  State state_;
  P2State p2_;
  bool in_frame_;
  bool probed_;     // a probe has been sent (the first goes out at once)
  bool spi_pixy2_;  // the bus is set up for a Pixy2
};

}  // namespace wmsn

#endif
