// The node's synchronised clock, exactly as protocol/SPEC.md section 5 specifies for nodes.
//
// Coarse mode (5.1): every beacon sets L = l, G = gateway_time_ms, skew = 0.
// Fine mode (5.2): keeps the newest SKEW_PAIRS (local receipt ms, beacon gateway ms) pairs and
// fits skew_ppm by least squares through the newest pair, in 64-bit integers with division
// truncating toward zero, so the gateway can recompute bit for bit what the node did.
// T(l') = G + d + (d * skew_ppm) / 1e6, d = l' - L (32-bit signed). Before any beacon T(l) = l.
// All arithmetic is integer; millis() wrap-around is handled by the signed 32-bit differences.
#ifndef WMSN_NODE_CLOCK_H
#define WMSN_NODE_CLOCK_H

#include <stdint.h>

#include "wmsn_protocol.h"

namespace wmsn {

class NodeClock {
 public:
  // |G - T(l)| beyond this (ms) in fine mode means the gateway restarted: forget the pairs.
  static const int32_t RESYNC_LIMIT_MS = WMSN_RESYNC_LIMIT_MS;

  NodeClock();

  // Apply a beacon received at local time l. gateway_ms is the beacon's gateway_time_ms;
  // fine / latency_valid are its FINE and LATENCY flags.
  void apply_beacon(uint32_t l, uint32_t gateway_ms, bool fine, bool latency_valid,
                    uint16_t latency_us);

  uint32_t now(uint32_t l) const;
  bool has_beacon() const { return has_beacon_; }
  bool fine() const { return fine_; }
  int16_t skew_ppm() const { return static_cast<int16_t>(skew_ppm_); }
  uint32_t anchor_local() const { return L_; }
  uint32_t anchor_gateway() const { return G_; }
  uint8_t pairs() const { return n_; }

 private:
  void fit();

  uint32_t pair_l_[WMSN_SKEW_PAIRS];  // oldest first
  uint32_t pair_g_[WMSN_SKEW_PAIRS];
  uint32_t L_;
  uint32_t G_;
  int32_t skew_ppm_;
  uint8_t n_;
  bool has_beacon_;
  bool fine_;
};

}  // namespace wmsn

#endif
