#include "node_clock.h"

namespace wmsn {

NodeClock::NodeClock() : L_(0), G_(0), skew_ppm_(0), n_(0), has_beacon_(false), fine_(false) {}

uint32_t NodeClock::now(uint32_t l) const {
  if (!has_beacon_) return l;
  const int32_t d = static_cast<int32_t>(l - L_);
  const int64_t corr = static_cast<int64_t>(d) * skew_ppm_ / 1000000;  // truncates toward zero
  return static_cast<uint32_t>(G_ + static_cast<uint32_t>(d) + static_cast<uint32_t>(corr));
}

void NodeClock::apply_beacon(uint32_t l, uint32_t gateway_ms, bool fine, bool latency_valid,
                             uint16_t latency_us) {
  if (!fine) {  // 5.1
    L_ = l;
    G_ = gateway_ms;
    skew_ppm_ = 0;
    n_ = 0;
    fine_ = false;
    has_beacon_ = true;
    return;
  }
  // 5.2 step 1
  const uint32_t G = latency_valid ? gateway_ms + (static_cast<uint32_t>(latency_us) + 500) / 1000
                                   : gateway_ms;
  // step 2
  if (n_ > 0) {
    const int32_t err = static_cast<int32_t>(G - now(l));
    if (err > RESYNC_LIMIT_MS || err < -RESYNC_LIMIT_MS) {
      n_ = 0;
      skew_ppm_ = 0;
    }
  }
  // step 3
  if (n_ == WMSN_SKEW_PAIRS) {
    for (uint8_t i = 1; i < WMSN_SKEW_PAIRS; ++i) {
      pair_l_[i - 1] = pair_l_[i];
      pair_g_[i - 1] = pair_g_[i];
    }
    --n_;
  }
  pair_l_[n_] = l;
  pair_g_[n_] = G;
  ++n_;
  // step 4
  if (n_ >= 2) fit();
  // step 5
  L_ = l;
  G_ = G;
  fine_ = true;
  has_beacon_ = true;
}

void NodeClock::fit() {
  const uint32_t Ln = pair_l_[n_ - 1];
  const uint32_t Gn = pair_g_[n_ - 1];
  int64_t num = 0;
  int64_t den = 0;
  for (uint8_t i = 0; i + 1 < n_; ++i) {
    const int32_t dl = static_cast<int32_t>(pair_l_[i] - Ln);
    const int32_t e = static_cast<int32_t>((pair_g_[i] - Gn) - static_cast<uint32_t>(dl));
    num += static_cast<int64_t>(dl) * e;
    den += static_cast<int64_t>(dl) * dl;
  }
  if (den == 0) return;  // pairs received in the same millisecond: no rate information
  const int64_t skew = 1000000LL * num / den;
  if (skew > WMSN_SKEW_LIMIT_PPM || skew < -static_cast<int64_t>(WMSN_SKEW_LIMIT_PPM)) {
    pair_l_[0] = Ln;
    pair_g_[0] = Gn;
    n_ = 1;
    return;
  }
  skew_ppm_ = static_cast<int32_t>(skew);
}

}  // namespace wmsn
