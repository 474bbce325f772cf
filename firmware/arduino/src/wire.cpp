#include "wire.h"

namespace wmsn {

uint16_t crc16_ccitt(const uint8_t* data, size_t len) {
  // Bitwise rather than a 512-byte table: flash and RAM matter more than speed for 72 bytes.
  uint16_t crc = 0xFFFF;
  for (size_t i = 0; i < len; ++i) {
    crc = static_cast<uint16_t>(crc ^ (static_cast<uint16_t>(data[i]) << 8));
    for (uint8_t k = 0; k < 8; ++k)
      crc = (crc & 0x8000) ? static_cast<uint16_t>((crc << 1) ^ 0x1021)
                           : static_cast<uint16_t>(crc << 1);
  }
  return crc;
}

void put_u16(uint8_t* p, uint16_t v) {
  p[0] = static_cast<uint8_t>(v >> 8);
  p[1] = static_cast<uint8_t>(v);
}

void put_u32(uint8_t* p, uint32_t v) {
  p[0] = static_cast<uint8_t>(v >> 24);
  p[1] = static_cast<uint8_t>(v >> 16);
  p[2] = static_cast<uint8_t>(v >> 8);
  p[3] = static_cast<uint8_t>(v);
}

uint16_t get_u16(const uint8_t* p) { return static_cast<uint16_t>((p[0] << 8) | p[1]); }

uint32_t get_u32(const uint8_t* p) {
  return (static_cast<uint32_t>(p[0]) << 24) | (static_cast<uint32_t>(p[1]) << 16) |
         (static_cast<uint32_t>(p[2]) << 8) | p[3];
}

namespace {

void seal(uint8_t* msg, size_t size) {
  put_u16(msg + size - WMSN_CRC_SIZE, crc16_ccitt(msg, size - WMSN_CRC_SIZE));
}

uint64_t field(uint16_t v, uint8_t bits, uint8_t shift) {
  const uint16_t max = static_cast<uint16_t>((1u << bits) - 1);
  return static_cast<uint64_t>(v > max ? max : v) << shift;
}

uint64_t signed_field(int16_t v, uint8_t bits, uint8_t shift) {
  const int16_t hi = static_cast<int16_t>((1 << (bits - 1)) - 1);
  const int16_t lo = static_cast<int16_t>(-hi - 1);
  const int16_t c = v > hi ? hi : (v < lo ? lo : v);
  const uint16_t mask = static_cast<uint16_t>((1u << bits) - 1);
  return static_cast<uint64_t>(static_cast<uint16_t>(c) & mask) << shift;
}

void pack_block(const PixyBlock& b, uint8_t* out) {
  put_u16(out + WMSN_BLOCK_OFF_SIGNATURE, b.signature);
  const uint64_t word = field(b.x, WMSN_BLOCK_X_BITS, WMSN_BLOCK_X_SHIFT) |
                        field(b.y, WMSN_BLOCK_Y_BITS, WMSN_BLOCK_Y_SHIFT) |
                        field(b.width, WMSN_BLOCK_WIDTH_BITS, WMSN_BLOCK_WIDTH_SHIFT) |
                        field(b.height, WMSN_BLOCK_HEIGHT_BITS, WMSN_BLOCK_HEIGHT_SHIFT) |
                        signed_field(b.angle, WMSN_BLOCK_ANGLE_BITS, WMSN_BLOCK_ANGLE_SHIFT);
  put_u16(out + WMSN_BLOCK_OFF_PACKED_HI, static_cast<uint16_t>(word >> 32));
  put_u32(out + WMSN_BLOCK_OFF_PACKED_LO, static_cast<uint32_t>(word));
}

uint8_t nibbles(uint8_t hi, uint8_t lo) {
  return static_cast<uint8_t>(((hi > 15 ? 15 : hi) << 4) | (lo > 15 ? 15 : lo));
}

}  // namespace

void pack_detection_report(const ReportFields& r, uint8_t* out) {
  for (uint8_t i = 0; i < WMSN_DETECTION_REPORT_SIZE; ++i) out[i] = 0;
  out[WMSN_DR_OFF_TYPE] = WMSN_MSG_DETECTION_REPORT;
  out[WMSN_DR_OFF_VERSION] = WMSN_VERSION;
  out[WMSN_DR_OFF_NODE_ID] = r.node_id;
  out[WMSN_DR_OFF_FLAGS] = r.flags;
  put_u16(out + WMSN_DR_OFF_SEQ, r.seq);
  put_u16(out + WMSN_DR_OFF_BEACON_SEQ, r.beacon_seq);
  put_u32(out + WMSN_DR_OFF_BEACON_LOCAL_MS, r.beacon_local_ms);
  put_u16(out + WMSN_DR_OFF_SKEW_PPM, static_cast<uint16_t>(r.skew_ppm));
  put_u32(out + WMSN_DR_OFF_KF0_TIME_MS, r.kf[0].time_ms);
  put_u16(out + WMSN_DR_OFF_KF1_DELTA_MS, static_cast<uint16_t>(r.kf[1].time_ms - r.kf[0].time_ms));
  out[WMSN_DR_OFF_COUNTS] = nibbles(r.kf[0].count, r.kf[1].count);
  out[WMSN_DR_OFF_DROPPED] = nibbles(r.kf[0].dropped, r.kf[1].dropped);
  for (uint8_t k = 0; k < WMSN_KEYFRAMES_PER_REPORT; ++k) {
    const KeyFrameData& kf = r.kf[k];
    const uint8_t n = kf.count > WMSN_BLOCKS_PER_KEYFRAME ? WMSN_BLOCKS_PER_KEYFRAME : kf.count;
    uint8_t* base = out + WMSN_DETECTION_BLOCKS_OFFSET + k * WMSN_BLOCKS_PER_KEYFRAME * WMSN_BLOCK_SIZE;
    for (uint8_t i = 0; i < n; ++i) pack_block(kf.blocks[i], base + i * WMSN_BLOCK_SIZE);
  }
  seal(out, WMSN_DETECTION_REPORT_SIZE);
}

void pack_node_status(const StatusFields& s, uint8_t* out) {
  out[WMSN_NS_OFF_TYPE] = WMSN_MSG_NODE_STATUS;
  out[WMSN_NS_OFF_VERSION] = WMSN_VERSION;
  out[WMSN_NS_OFF_NODE_ID] = s.node_id;
  out[WMSN_NS_OFF_FLAGS] = s.flags;
  put_u16(out + WMSN_NS_OFF_SEQ, s.seq);
  out[WMSN_NS_OFF_FW_MAJOR] = s.fw_major;
  out[WMSN_NS_OFF_FW_MINOR] = s.fw_minor;
  put_u32(out + WMSN_NS_OFF_UPTIME_MS, s.uptime_ms);
  put_u16(out + WMSN_NS_OFF_FREE_RAM, s.free_ram);
  out[WMSN_NS_OFF_PIXY_TYPE] = s.pixy_type;
  out[WMSN_NS_OFF_RESET_CAUSE] = s.reset_cause;
  put_u16(out + WMSN_NS_OFF_REPORTS_SENT, s.reports_sent);
  put_u16(out + WMSN_NS_OFF_TX_FAILURES, s.tx_failures);
  put_u16(out + WMSN_NS_OFF_BEACONS_RECEIVED, s.beacons_received);
  put_u16(out + WMSN_NS_OFF_PIXY_ERRORS, s.pixy_errors);
  put_u16(out + WMSN_NS_OFF_PIXY_FRAMES, s.pixy_frames);
  seal(out, WMSN_NODE_STATUS_SIZE);
}

void pack_vision_report(const VisionFields& v, uint8_t* out) {
  const uint8_t n = v.count > WMSN_MARKERS_PER_FRAME ? WMSN_MARKERS_PER_FRAME : v.count;
  out[WMSN_VR_OFF_TYPE] = WMSN_MSG_VISION_REPORT;
  out[WMSN_VR_OFF_VERSION] = WMSN_VERSION;
  out[WMSN_VR_OFF_NODE_ID] = v.node_id;
  out[WMSN_VR_OFF_PART] = nibbles(0, 1);  // part 0 of 1
  put_u16(out + WMSN_VR_OFF_SEQ, v.seq);
  out[WMSN_VR_OFF_FLAGS] = 0;  // no compass
  put_u16(out + WMSN_VR_OFF_COMPASS, 0);
  out[WMSN_VR_OFF_COUNT] = n;
  for (uint8_t i = 0; i < n; ++i) {
    uint8_t* e = out + WMSN_VR_LAYOUT_SIZE + i * WMSN_VR_ENTRY_LAYOUT_SIZE;
    put_u16(e + WMSN_VR_ENTRY_OFF_RANGE_MM, v.entries[i].range_mm);
    put_u16(e + WMSN_VR_ENTRY_OFF_BEARING, static_cast<uint16_t>(v.entries[i].bearing));
  }
  seal(out, vision_report_size(n));
}

void pack_sync_beacon(const Beacon& b, uint8_t* out) {
  out[WMSN_SB_OFF_TYPE] = WMSN_MSG_SYNC_BEACON;
  out[WMSN_SB_OFF_VERSION] = WMSN_VERSION;
  out[WMSN_SB_OFF_NODE_ID] = b.node_id;
  out[WMSN_SB_OFF_FLAGS] = b.flags;
  put_u16(out + WMSN_SB_OFF_BEACON_SEQ, b.beacon_seq);
  put_u32(out + WMSN_SB_OFF_GATEWAY_TIME_MS, b.gateway_time_ms);
  put_u16(out + WMSN_SB_OFF_KEYFRAME_PERIOD_MS, b.keyframe_period_ms);
  put_u16(out + WMSN_SB_OFF_REPORT_PERIOD_MS, b.report_period_ms);
  put_u16(out + WMSN_SB_OFF_SLOT_OFFSET_MS, b.slot_offset_ms);
  put_u16(out + WMSN_SB_OFF_SLOT_LENGTH_MS, b.slot_length_ms);
  put_u16(out + WMSN_SB_OFF_SYNC_PERIOD_MS, b.sync_period_ms);
  put_u16(out + WMSN_SB_OFF_LATENCY_US, b.latency_us);
  seal(out, WMSN_SYNC_BEACON_SIZE);
}

BeaconResult parse_sync_beacon(const uint8_t* rf, uint8_t len, Beacon* out) {
  if (len < 2 || rf[WMSN_SB_OFF_TYPE] != WMSN_MSG_SYNC_BEACON) return BEACON_NOT_A_BEACON;
  if (len != WMSN_SYNC_BEACON_SIZE) return BEACON_BAD_LENGTH;
  if (get_u16(rf + len - WMSN_CRC_SIZE) != crc16_ccitt(rf, len - WMSN_CRC_SIZE)) return BEACON_BAD_CRC;
  if (rf[WMSN_SB_OFF_VERSION] != WMSN_VERSION) return BEACON_BAD_VERSION;
  Beacon b;
  b.node_id = rf[WMSN_SB_OFF_NODE_ID];
  b.flags = rf[WMSN_SB_OFF_FLAGS];
  b.beacon_seq = get_u16(rf + WMSN_SB_OFF_BEACON_SEQ);
  b.gateway_time_ms = get_u32(rf + WMSN_SB_OFF_GATEWAY_TIME_MS);
  b.keyframe_period_ms = get_u16(rf + WMSN_SB_OFF_KEYFRAME_PERIOD_MS);
  b.report_period_ms = get_u16(rf + WMSN_SB_OFF_REPORT_PERIOD_MS);
  b.slot_offset_ms = get_u16(rf + WMSN_SB_OFF_SLOT_OFFSET_MS);
  b.slot_length_ms = get_u16(rf + WMSN_SB_OFF_SLOT_LENGTH_MS);
  b.sync_period_ms = get_u16(rf + WMSN_SB_OFF_SYNC_PERIOD_MS);
  b.latency_us = get_u16(rf + WMSN_SB_OFF_LATENCY_US);
  // The same checks protocol.messages.SyncBeacon makes: two key frames per report period.
  if (b.keyframe_period_ms == 0 || b.slot_length_ms == 0 || b.sync_period_ms == 0 ||
      b.report_period_ms != b.keyframe_period_ms * WMSN_KEYFRAMES_PER_REPORT ||
      (b.slot_offset_ms != WMSN_SB_SLOT_DERIVE && b.slot_offset_ms >= b.report_period_ms))
    return BEACON_BAD_PERIODS;
  *out = b;
  return BEACON_OK;
}

uint16_t beacon_slot_for(const Beacon& b, uint8_t node_id) {
  if (b.slot_offset_ms != WMSN_SB_SLOT_DERIVE) return b.slot_offset_ms;
  uint16_t slots = static_cast<uint16_t>(b.report_period_ms / b.slot_length_ms);
  if (slots == 0) slots = 1;
  return static_cast<uint16_t>(((node_id - 1) % slots) * b.slot_length_ms);
}

}  // namespace wmsn
