// Application payloads the node sends and receives, packed byte by byte from the offsets in
// the generated wmsn_protocol.h (protocol/SPEC.md). No Arduino dependency.
//
// Every payload ends with CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, big-endian on the
// wire) over the bytes before it. Fields are big-endian; writing them one byte at a time keeps
// the AVR's own byte order out of the picture. Values wider than their wire field saturate
// instead of wrapping, so a corrupt camera word cannot turn into a plausible other position.
#ifndef WMSN_WIRE_H
#define WMSN_WIRE_H

#include <stddef.h>
#include <stdint.h>

#include "pixy.h"
#include "wmsn_protocol.h"

namespace wmsn {

uint16_t crc16_ccitt(const uint8_t* data, size_t len);

void put_u16(uint8_t* p, uint16_t v);
void put_u32(uint8_t* p, uint32_t v);
uint16_t get_u16(const uint8_t* p);
uint32_t get_u32(const uint8_t* p);

struct KeyFrameData {
  uint32_t time_ms;  // gateway time the node claims for the key frame
  uint8_t count;     // blocks used, 0..WMSN_BLOCKS_PER_KEYFRAME
  uint8_t dropped;   // blocks seen but not sent, saturates at 15
  PixyBlock blocks[WMSN_BLOCKS_PER_KEYFRAME];
};

struct ReportFields {
  uint8_t node_id;
  uint8_t flags;
  uint16_t seq;
  uint16_t beacon_seq;
  uint32_t beacon_local_ms;
  int16_t skew_ppm;
  KeyFrameData kf[WMSN_KEYFRAMES_PER_REPORT];
};

struct StatusFields {
  uint8_t node_id;
  uint8_t flags;
  uint16_t seq;
  uint8_t fw_major;
  uint8_t fw_minor;
  uint32_t uptime_ms;
  uint16_t free_ram;
  uint8_t pixy_type;
  uint8_t reset_cause;
  uint16_t reports_sent;
  uint16_t tx_failures;
  uint16_t beacons_received;
  uint16_t pixy_errors;
  uint16_t pixy_frames;
};

struct Beacon {
  uint8_t node_id;
  uint8_t flags;
  uint16_t beacon_seq;
  uint32_t gateway_time_ms;
  uint16_t keyframe_period_ms;
  uint16_t report_period_ms;
  uint16_t slot_offset_ms;
  uint16_t slot_length_ms;
  uint16_t sync_period_ms;
  uint16_t latency_us;
};

struct VisionEntry {
  uint16_t range_mm;
  int16_t bearing;  // 1e-4 rad, counter-clockwise from the camera axis
};

struct VisionFields {
  uint8_t node_id;
  uint16_t seq;
  uint8_t count;  // 0..WMSN_MARKERS_PER_FRAME
  VisionEntry entries[WMSN_MARKERS_PER_FRAME];
};

// The size of a VisionReport with `count` entries (SPEC.md 3.3).
inline uint8_t vision_report_size(uint8_t count) {
  return static_cast<uint8_t>(WMSN_VR_LAYOUT_SIZE + count * WMSN_VR_ENTRY_LAYOUT_SIZE + WMSN_CRC_SIZE);
}

// out must hold WMSN_DETECTION_REPORT_SIZE bytes.
void pack_detection_report(const ReportFields& r, uint8_t* out);
// out must hold WMSN_NODE_STATUS_SIZE bytes.
void pack_node_status(const StatusFields& s, uint8_t* out);
// One part of one round, no compass; out must hold vision_report_size(v.count) bytes.
void pack_vision_report(const VisionFields& v, uint8_t* out);
// out must hold WMSN_SYNC_BEACON_SIZE bytes (the node never sends one; the host tests do).
void pack_sync_beacon(const Beacon& b, uint8_t* out);

enum BeaconResult : uint8_t {
  BEACON_OK = 0,
  BEACON_NOT_A_BEACON,  // another message type: not an error for the beacon parser
  BEACON_BAD_LENGTH,
  BEACON_BAD_CRC,
  BEACON_BAD_VERSION,
  BEACON_BAD_PERIODS,
};
BeaconResult parse_sync_beacon(const uint8_t* rf, uint8_t len, Beacon* out);

// The slot offset (ms) `node_id` uses under beacon b (SPEC.md: 0xFFFF means derive it).
uint16_t beacon_slot_for(const Beacon& b, uint8_t node_id);

}  // namespace wmsn

#endif
