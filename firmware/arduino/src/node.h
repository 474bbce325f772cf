// The camera node's behaviour: beacons in, key frames sampled on the synchronised instants,
// DetectionReports out in the node's slot, NodeStatus at boot and every minute
// (protocol/SPEC.md section 5). No Arduino dependency: the hardware comes in through NodeHal,
// so the same code runs in the .ino, in the host driver and (compiled for the AVR) in simavr.
//
// Key frames (5.3): the key frame of instant K is the first PIXY frame read with T >= K, claimed
// at that T (coarse), or, in fine mode, interpolated to K from the previous frame and claimed K.
//
// Interpretations of SPEC.md where it leaves room (documented in firmware/arduino/README.md):
// - A Pixy that sees nothing sends only idle words, so no frame is ever read: when no frame has
//   been read EMPTY_AFTER_MS after K, the key frame is valid with zero blocks, claimed at T.
// - An invalid key frame keeps the timestamp of its instant (K0 or K0 + 500) rather than 0, so
//   kf1_delta_ms fits and a lone valid KF1 keeps its time.
// - The beacon "in effect" that a report names is the one the node used for its latest sampled
//   key frame (for a report with no key frames: the one in effect when it is sent).
// - A beacon that moves T backwards by more than 50 ms (the first beacon, a gateway restart)
//   starts a new epoch: the key-frame and report schedule restart from the new T, instead of
//   waiting for T to come back to instants sampled in the old time base.
#ifndef WMSN_NODE_H
#define WMSN_NODE_H

#include <stdint.h>

#include "node_clock.h"
#include "pixy.h"
#include "wire.h"
#include "wmsn_protocol.h"
#include "xbee.h"

namespace wmsn {

struct NodeHal {
  uint32_t (*millis)();
  int16_t (*uart_read)();      // next received byte, or -1
  uint8_t (*uart_room)();      // bytes the UART can take now without blocking
  void (*uart_write)(uint8_t b);
  SpiTransfer spi;
  uint16_t (*free_ram)();
  SpiSetup spi_setup;  // SPI mode and clock for the camera type found (may be null)
};

// Fine-mode interpolation of a frame read at t_new to the instant K (SPEC.md 5.3): each block
// of cur whose signature occurs in prev (the prev block of that signature nearest in
// |dx| + |dy|) gets x, y interpolated linearly, rounded half away from zero; width, height,
// angle come from cur.
// Returns false (out untouched) when prev is missing or further than INTERP_MAX_GAP_MS back.
bool interpolate_key_frame(const PixyBlock* prev, uint8_t nprev, uint32_t t_prev,
                           const PixyBlock* cur, uint8_t ncur, uint32_t t_new, uint32_t K,
                           PixyBlock* out);

// A node marker's range and bearing from its PIXY block (SPEC.md 5.5): with f the focal length
// (focal_dpx, 0.1 px) and D = WMSN_MARKER_DIAMETER_MM, range = f D / height (the pinhole size
// of a sphere seen near the axis) and bearing = atan2(cx - x, f), counter-clockwise from the
// camera axis, with cx the image centre column (160 for a CMUcam5, 158 for a Pixy2). Returns
// false (out untouched) for a block of zero height or a focal length of 0.
bool marker_observation(const PixyBlock& m, uint8_t pixy_type, uint16_t focal_dpx,
                        VisionEntry* out);

class Node {
 public:
  static const uint8_t FW_MAJOR = 1;
  static const uint8_t FW_MINOR = 0;
  static const uint8_t PIXY_WORDS_PER_PASS = 16;
  static const uint16_t BOOT_STATUS_DELAY_MS = WMSN_BOOT_STATUS_DELAY_MS;
  // One PIXY frame period plus 2 ms: a camera that completed no frame by then saw nothing.
  static const uint8_t EMPTY_AFTER_MS = WMSN_EMPTY_AFTER_MS;

  // focal_dpx: the camera's focal length in 0.1 px for the marker ranges (SPEC.md 5.5).
  Node(const NodeHal& hal, uint8_t node_id, uint8_t reset_cause,
       uint16_t focal_dpx = WMSN_DEFAULT_FOCAL_DPX);

  // One pass of the main loop; never blocks.
  void loop();

  // For the host driver and tests.
  const NodeClock& clock() const { return clock_; }
  uint16_t reports_sent() const { return reports_sent_; }

 private:
  struct PendingReport {
    uint32_t j;  // report period index
    bool used;
    uint8_t flags;
    uint16_t beacon_seq;
    uint32_t beacon_local_ms;
    int16_t skew_ppm;
    KeyFrameData kf[WMSN_KEYFRAMES_PER_REPORT];
  };

  void handle_frame(const XbeeFrame& f, uint32_t l);
  void handle_beacon(const Beacon& b, uint32_t l);
  void restart_schedule(uint32_t T);
  void on_pixy_frame(uint32_t T);
  void sample(uint32_t claimed, uint8_t interp_flag, const PixyBlock* blocks, uint8_t count,
              uint8_t dropped);
  PendingReport& report_for(uint32_t j);
  bool send_report(uint32_t j, uint32_t l);
  bool send_status(uint32_t l);
  void keep_markers(uint32_t l);
  bool send_vision();
  bool synced(uint32_t l) const;
  uint8_t live_flags(uint32_t l) const;
  uint8_t next_frame_id();
  void pump_tx();

  NodeHal hal_;
  XbeeRx rx_;
  XbeeTx tx_;
  PixyClient pixy_;
  NodeClock clock_;
  Beacon schedule_;  // periods and slot in force (defaults before the first beacon)
  PendingReport reports_[2];
  uint8_t msg_[WMSN_DETECTION_REPORT_SIZE];
  uint32_t next_kf_;       // index of the next key-frame instant to sample
  uint32_t next_report_;   // report period index to send next
  uint32_t last_beacon_l_;
  uint32_t last_pixy_frame_l_;
  uint32_t prev_T_;  // T when the previous PIXY frame was read
  PixyBlock prev_blocks_[WMSN_BLOCKS_PER_KEYFRAME];
  uint8_t prev_count_;
  uint32_t last_status_l_;
  uint16_t seq_;
  uint16_t status_seq_;
  uint16_t beacon_seq_;
  uint16_t reports_sent_;
  uint16_t tx_failures_;
  uint16_t beacons_received_;
  uint16_t slot_ms_;
  uint8_t node_id_;
  uint8_t reset_cause_;
  uint8_t frame_id_;
  bool joined_;
  bool boot_status_sent_;
  bool status_due_;
  uint8_t status_pixy_type_;  // pixy_type of the last NodeStatus sent
  bool first_report_;
  bool have_pixy_frame_;
  // Node markers (SPEC.md 5.5): the latest frame's, as range and bearing, and when seen.
  VisionFields vision_;
  uint32_t vision_seen_l_;
  uint32_t vision_sent_l_;
  uint16_t focal_dpx_;
  bool vision_due_;
  bool vision_ever_sent_;
};

}  // namespace wmsn

#endif
