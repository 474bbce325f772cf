#include "node.h"

#ifdef __AVR__
#include <avr/pgmspace.h>
#define WMSN_TABLE_READ(t, i) static_cast<int32_t>(pgm_read_dword(&(t)[i]))
#else
#define PROGMEM
#define WMSN_TABLE_READ(t, i) ((t)[i])
#endif

namespace wmsn {

namespace {
const uint8_t MAX_RX_BYTES_PER_PASS = 64;

Beacon default_schedule() {
  Beacon b;
  b.node_id = WMSN_SB_NODE_BROADCAST;
  b.flags = 0;
  b.beacon_seq = 0;
  b.gateway_time_ms = 0;
  b.keyframe_period_ms = WMSN_DEFAULT_KEYFRAME_PERIOD_MS;
  b.report_period_ms = WMSN_DEFAULT_REPORT_PERIOD_MS;
  b.slot_offset_ms = static_cast<uint16_t>(WMSN_SB_SLOT_DERIVE);
  b.slot_length_ms = WMSN_DEFAULT_SLOT_LENGTH_MS;
  b.sync_period_ms = WMSN_DEFAULT_SYNC_PERIOD_MS;
  b.latency_us = 0;
  return b;
}

// atan(2^-i) in units of 1e-4 rad / 16, for the CORDIC in atan_ratio() (in flash on the AVR).
const int32_t ATAN_TABLE[16] PROGMEM = {125664, 74184, 39197, 19897, 9987, 4998, 2500, 1250,
                                625,    312,   156,   78,    39,    20,   10,   5};

// atan(y / x) for x > 0, in 1e-4 rad, by 16 CORDIC vectoring steps (integer only: the AVR's
// float atan2 would cost 2.4 KB of flash). Within 1e-4 rad of atan2 for |y| <= x.
int16_t atan_ratio(int32_t y, int32_t x) {
  x <<= 8;
  y <<= 8;
  int32_t z = 0;
  for (uint8_t i = 0; i < 16; ++i) {
    const int32_t xs = x >> i;
    const int32_t ys = y >> i;
    if (y > 0) {
      x += ys;
      y -= xs;
      z += WMSN_TABLE_READ(ATAN_TABLE, i);
    } else {
      x -= ys;
      y += xs;
      z -= WMSN_TABLE_READ(ATAN_TABLE, i);
    }
  }
  return static_cast<int16_t>(z >= 0 ? (z + 8) / 16 : (z - 8) / 16);
}

// num / den (den > 0) rounded half away from zero (SPEC.md 5.3): the half span takes the sign
// of the numerator, so motion left/up rounds as motion right/down does; a fixed +half with C's
// truncation toward zero would bias every negative quotient by up to +1 px.
int32_t round_div(int32_t num, int32_t den) {
  const int32_t half = den / 2;
  return (num >= 0 ? num + half : num - half) / den;
}
}  // namespace

Node::Node(const NodeHal& hal, uint8_t node_id, uint8_t reset_cause, uint16_t focal_dpx)
    : hal_(hal),
      pixy_(hal.spi, hal.spi_setup),
      schedule_(default_schedule()),
      next_kf_(0),
      next_report_(0),
      last_beacon_l_(0),
      last_pixy_frame_l_(0),
      prev_T_(0),
      prev_count_(0),
      last_status_l_(0),
      seq_(0),
      status_seq_(0),
      beacon_seq_(0),
      reports_sent_(0),
      tx_failures_(0),
      beacons_received_(0),
      slot_ms_(0),
      node_id_(node_id),
      reset_cause_(reset_cause),
      frame_id_(0),
      joined_(false),
      boot_status_sent_(false),
      status_due_(false),
      status_pixy_type_(0),
      first_report_(true),
      have_pixy_frame_(false),
      vision_seen_l_(0),
      vision_sent_l_(0),
      focal_dpx_(focal_dpx),
      vision_due_(false),
      vision_ever_sent_(false) {
  vision_.node_id = node_id;
  vision_.seq = 0;
  vision_.count = 0;
  slot_ms_ = beacon_slot_for(schedule_, node_id_);
  restart_schedule(clock_.now(hal_.millis()));
}

void Node::restart_schedule(uint32_t T) {
  const uint32_t P = schedule_.keyframe_period_ms;
  next_kf_ = T / P + (T % P ? 1 : 0);
  next_report_ = next_kf_ / WMSN_KEYFRAMES_PER_REPORT;
  reports_[0].used = false;
  reports_[1].used = false;
}

void Node::loop() {
  XbeeFrame f;
  for (uint8_t i = 0; i < MAX_RX_BYTES_PER_PASS; ++i) {
    const int16_t c = hal_.uart_read();
    if (c < 0) break;
    // The receipt time of a beacon is when its whole frame has been parsed (SPEC.md 5.1).
    if (rx_.feed(static_cast<uint8_t>(c), &f)) handle_frame(f, hal_.millis());
  }

  if (pixy_.poll(PIXY_WORDS_PER_PASS, hal_.millis())) {
    const uint32_t lf = hal_.millis();
    on_pixy_frame(clock_.now(lf));
    keep_markers(lf);
    have_pixy_frame_ = true;
    last_pixy_frame_l_ = lf;
  }

  const uint32_t l = hal_.millis();
  const uint32_t T = clock_.now(l);
  if (static_cast<int32_t>(T - next_kf_ * schedule_.keyframe_period_ms) >= EMPTY_AFTER_MS)
    sample(T, 0, prev_blocks_, 0, 0);

  if (tx_.idle()) {
    const uint32_t due = (next_report_ + 1) * schedule_.report_period_ms + slot_ms_;
    if (static_cast<int32_t>(T - due) >= 0) {
      if (send_report(next_report_, l)) {
        ++next_report_;
        if (boot_status_sent_ && l - last_status_l_ >= WMSN_STATUS_PERIOD_MS) status_due_ = true;
        // SPEC 5.5: a VisionReport right after a report in the slot, at most every
        // VISION_PERIOD_MS, when markers were seen within VISION_MAX_AGE_MS.
        if (vision_.count > 0 && l - vision_seen_l_ <= WMSN_VISION_MAX_AGE_MS &&
            (!vision_ever_sent_ || l - vision_sent_l_ >= WMSN_VISION_PERIOD_MS))
          vision_due_ = true;
      }
    } else if (boot_status_sent_ && pixy_.camera_type() != status_pixy_type_) {
      status_due_ = true;  // SPEC 5.3: tell the gateway the camera type as soon as it changes
      if (send_status(l)) status_due_ = false;
    } else if (!boot_status_sent_ && (joined_ || l >= BOOT_STATUS_DELAY_MS)) {
      if (send_status(l)) boot_status_sent_ = true;
    } else if (status_due_) {
      if (send_status(l)) status_due_ = false;
    } else if (vision_due_) {
      if (send_vision()) {
        vision_due_ = false;
        vision_sent_l_ = l;
        vision_ever_sent_ = true;
      }
    }
  }
  pump_tx();
}

void Node::handle_frame(const XbeeFrame& f, uint32_t l) {
  switch (f.type) {
    case XBEE_RX_PACKET: {
      XbeeRxPacket p;
      Beacon b;
      if (!xbee_parse_rx_packet(f, &p)) return;
      if (parse_sync_beacon(p.rf, p.rf_len, &b) != BEACON_OK) return;
      if (b.node_id != node_id_ && b.node_id != WMSN_SB_NODE_BROADCAST) return;
      handle_beacon(b, l);
      return;
    }
    case XBEE_TX_STATUS: {
      XbeeTxStatus s;
      if (xbee_parse_tx_status(f, &s) && s.delivery != 0) ++tx_failures_;
      return;
    }
    case XBEE_MODEM_STATUS: {
      uint8_t s;
      if (xbee_parse_modem_status(f, &s) && (s == 0x02 || s == 0x06)) joined_ = true;
      return;
    }
    default:
      return;
  }
}

void Node::handle_beacon(const Beacon& b, uint32_t l) {
  const bool had_beacon = clock_.has_beacon();
  const bool periods_changed = b.keyframe_period_ms != schedule_.keyframe_period_ms ||
                               b.report_period_ms != schedule_.report_period_ms;
  const uint32_t before = clock_.now(l);
  clock_.apply_beacon(l, b.gateway_time_ms, (b.flags & WMSN_SB_FLAG_FINE) != 0,
                      (b.flags & WMSN_SB_FLAG_LATENCY) != 0, b.latency_us);
  const uint32_t after = clock_.now(l);
  schedule_ = b;
  slot_ms_ = beacon_slot_for(b, node_id_);
  beacon_seq_ = b.beacon_seq;
  last_beacon_l_ = l;
  ++beacons_received_;

  const int32_t jump = static_cast<int32_t>(after - before);
  const int32_t far = WMSN_EPOCH_JUMP_FORWARD_REPORTS * static_cast<int32_t>(b.report_period_ms);
  if (!had_beacon || periods_changed || jump < -WMSN_EPOCH_JUMP_BACK_MS || jump > far) {
    restart_schedule(after);
  } else {
    // The beacon itself moved T forward past the next instant: skip it (SPEC.md 5.3), its
    // KF*_VALID stays clear. An instant T had already reached keeps waiting for its frame.
    const uint32_t K = next_kf_ * b.keyframe_period_ms;
    if (static_cast<int32_t>(before - K) < 0 && static_cast<int32_t>(after - K) >= 0)
      next_kf_ = after / b.keyframe_period_ms + 1;
  }
}

Node::PendingReport& Node::report_for(uint32_t j) {
  PendingReport& r = reports_[j & 1];
  if (!r.used || r.j != j) {
    r.used = true;
    r.j = j;
    r.flags = WMSN_DR_FLAG_SYNCED;  // cleared by a key frame sampled while not synced
    r.beacon_seq = beacon_seq_;
    r.beacon_local_ms = clock_.anchor_local();
    r.skew_ppm = clock_.skew_ppm();
    const uint32_t K0 = j * schedule_.report_period_ms;
    for (uint8_t k = 0; k < WMSN_KEYFRAMES_PER_REPORT; ++k) {
      r.kf[k].time_ms = K0 + k * schedule_.keyframe_period_ms;
      r.kf[k].count = 0;
      r.kf[k].dropped = 0;
    }
  }
  return r;
}

bool interpolate_key_frame(const PixyBlock* prev, uint8_t nprev, uint32_t t_prev,
                           const PixyBlock* cur, uint8_t ncur, uint32_t t_new, uint32_t K,
                           PixyBlock* out) {
  const int32_t span = static_cast<int32_t>(t_new - t_prev);
  if (nprev == 0 || span <= 0 || span > WMSN_INTERP_MAX_GAP_MS) return false;
  const int32_t part = static_cast<int32_t>(K - t_prev);
  for (uint8_t i = 0; i < ncur; ++i) {
    const PixyBlock& n = cur[i];
    out[i] = n;
    const PixyBlock* best = 0;
    int32_t best_dist = 0;
    for (uint8_t k = 0; k < nprev; ++k) {
      if (prev[k].signature != n.signature) continue;
      const int32_t dx = static_cast<int32_t>(n.x) - prev[k].x;
      const int32_t dy = static_cast<int32_t>(n.y) - prev[k].y;
      const int32_t dist = (dx < 0 ? -dx : dx) + (dy < 0 ? -dy : dy);
      if (!best || dist < best_dist) {
        best = &prev[k];
        best_dist = dist;
      }
    }
    if (!best) continue;  // no partner: sent as read
    const int32_t x = best->x + round_div((static_cast<int32_t>(n.x) - best->x) * part, span);
    const int32_t y = best->y + round_div((static_cast<int32_t>(n.y) - best->y) * part, span);
    out[i].x = static_cast<uint16_t>(x < 0 ? 0 : x);
    out[i].y = static_cast<uint16_t>(y < 0 ? 0 : y);
  }
  return true;
}

void Node::on_pixy_frame(uint32_t T) {
  const uint32_t K = next_kf_ * schedule_.keyframe_period_ms;
  const uint8_t n = pixy_.count();
  PixyBlock cur[WMSN_BLOCKS_PER_KEYFRAME];
  for (uint8_t i = 0; i < n; ++i) cur[i] = pixy_.block(i);
  if (static_cast<int32_t>(T - K) >= 0) {
    PixyBlock interp[WMSN_BLOCKS_PER_KEYFRAME];
    if (clock_.fine() &&
        interpolate_key_frame(prev_blocks_, prev_count_, prev_T_, cur, n, T, K, interp)) {
      sample(K, 1, interp, n, pixy_.dropped());
    } else {
      sample(T, 0, cur, n, pixy_.dropped());
    }
  }
  for (uint8_t i = 0; i < n; ++i) prev_blocks_[i] = cur[i];
  prev_count_ = n;
  prev_T_ = T;
}

void Node::sample(uint32_t claimed, uint8_t interp_flag, const PixyBlock* blocks, uint8_t count,
                  uint8_t dropped) {
  const uint32_t index = claimed / schedule_.keyframe_period_ms;
  PendingReport& r = report_for(index / WMSN_KEYFRAMES_PER_REPORT);
  const uint8_t k = static_cast<uint8_t>(index % WMSN_KEYFRAMES_PER_REPORT);
  KeyFrameData& kf = r.kf[k];
  kf.time_ms = claimed;
  kf.count = count;
  kf.dropped = dropped;
  for (uint8_t i = 0; i < count; ++i) kf.blocks[i] = blocks[i];
  r.flags |= k == 0 ? WMSN_DR_FLAG_KF0_VALID : WMSN_DR_FLAG_KF1_VALID;
  if (interp_flag) r.flags |= k == 0 ? WMSN_DR_FLAG_KF0_INTERP : WMSN_DR_FLAG_KF1_INTERP;
  if (!synced(hal_.millis())) r.flags &= static_cast<uint8_t>(~WMSN_DR_FLAG_SYNCED);
  r.beacon_seq = beacon_seq_;
  r.beacon_local_ms = clock_.anchor_local();
  r.skew_ppm = clock_.skew_ppm();
  next_kf_ = index + 1;
}

bool marker_observation(const PixyBlock& m, uint8_t pixy_type, uint16_t focal_dpx,
                        VisionEntry* out) {
  if (m.height == 0 || focal_dpx == 0) return false;
  const uint32_t num = static_cast<uint32_t>(focal_dpx) * WMSN_MARKER_DIAMETER_MM;
  const uint32_t den = 10UL * m.height;
  const uint32_t range = (num + den / 2) / den;
  out->range_mm = static_cast<uint16_t>(range > 0xFFFF ? 0xFFFF : range);
  const int16_t cx = pixy_type == WMSN_PIXY_PIXY2 ? 158 : 160;
  const int32_t dx = 10L * (cx - static_cast<int16_t>(m.x));  // 0.1 px, as focal_dpx
  out->bearing = atan_ratio(dx, focal_dpx);
  return true;
}

void Node::keep_markers(uint32_t l) {
  const uint8_t n = pixy_.marker_count();
  if (n == 0) return;
  uint8_t kept = 0;
  for (uint8_t i = 0; i < n; ++i)
    if (marker_observation(pixy_.marker(i), pixy_.camera_type(), focal_dpx_,
                           &vision_.entries[kept]))
      ++kept;
  if (kept == 0) return;
  vision_.count = kept;
  vision_seen_l_ = l;
}

bool Node::send_vision() {
  pack_vision_report(vision_, msg_);
  if (!tx_.transmit_to_coordinator(next_frame_id(), 0, msg_, vision_report_size(vision_.count)))
    return false;
  ++vision_.seq;
  return true;
}

bool Node::synced(uint32_t l) const {
  return clock_.has_beacon() &&
         l - last_beacon_l_ <= static_cast<uint32_t>(WMSN_SYNC_LOST_BEACONS) * schedule_.sync_period_ms;
}

uint8_t Node::live_flags(uint32_t l) const {
  uint8_t flags = 0;
  if (have_pixy_frame_ && l - last_pixy_frame_l_ <= schedule_.keyframe_period_ms)
    flags |= WMSN_DR_FLAG_PIXY_OK;
  if (synced(l)) flags |= WMSN_DR_FLAG_SYNCED;
  if (clock_.fine()) flags |= WMSN_DR_FLAG_FINE;
  return flags;
}

uint8_t Node::next_frame_id() {
  if (++frame_id_ == 0) frame_id_ = 1;  // 0 would suppress the 0x8B status
  return frame_id_;
}

bool Node::send_report(uint32_t j, uint32_t l) {
  PendingReport& r = report_for(j);
  ReportFields f;
  f.node_id = node_id_;
  // SYNCED is the key frames' (SPEC.md 5.3): set when every sampled key frame was sampled
  // while synced; a report with no sampled key frame takes it from the moment it is sent.
  const uint8_t live = live_flags(l);
  const bool sampled = (r.flags & (WMSN_DR_FLAG_KF0_VALID | WMSN_DR_FLAG_KF1_VALID)) != 0;
  const uint8_t synced_flag = (sampled ? r.flags : live) & WMSN_DR_FLAG_SYNCED;
  f.flags = static_cast<uint8_t>(((r.flags | live) & ~WMSN_DR_FLAG_SYNCED) | synced_flag |
                                 (first_report_ ? WMSN_DR_FLAG_FIRST : 0));
  f.seq = seq_;
  f.beacon_seq = r.beacon_seq;
  f.beacon_local_ms = r.beacon_local_ms;
  f.skew_ppm = r.skew_ppm;
  for (uint8_t k = 0; k < WMSN_KEYFRAMES_PER_REPORT; ++k) f.kf[k] = r.kf[k];
  pack_detection_report(f, msg_);
  if (!tx_.transmit_to_coordinator(next_frame_id(), 0, msg_, WMSN_DETECTION_REPORT_SIZE))
    return false;
  r.used = false;
  ++seq_;
  ++reports_sent_;
  first_report_ = false;
  return true;
}

bool Node::send_status(uint32_t l) {
  StatusFields s;
  s.node_id = node_id_;
  s.flags = live_flags(l);
  s.seq = status_seq_;
  s.fw_major = FW_MAJOR;
  s.fw_minor = FW_MINOR;
  s.uptime_ms = l;
  s.free_ram = hal_.free_ram();
  s.pixy_type = pixy_.camera_type();
  s.reset_cause = reset_cause_;
  s.reports_sent = reports_sent_;
  s.tx_failures = tx_failures_;
  s.beacons_received = beacons_received_;
  s.pixy_errors = pixy_.checksum_errors();
  s.pixy_frames = pixy_.frames();
  pack_node_status(s, msg_);
  if (!tx_.transmit_to_coordinator(next_frame_id(), 0, msg_, WMSN_NODE_STATUS_SIZE)) return false;
  ++status_seq_;
  last_status_l_ = l;
  status_pixy_type_ = s.pixy_type;
  return true;
}

void Node::pump_tx() {
  uint8_t chunk[16];
  uint8_t room = hal_.uart_room();
  if (room > sizeof(chunk)) room = sizeof(chunk);
  const uint8_t n = tx_.pump(chunk, room);
  for (uint8_t i = 0; i < n; ++i) hal_.uart_write(chunk[i]);
}

}  // namespace wmsn
