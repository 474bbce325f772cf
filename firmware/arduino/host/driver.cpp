// Host driver: the firmware's plain C++ logic compiled with g++, driven line by line from
// stdin by the pytest tests (tests/firmware/test_firmware_host.py). Each command prints one
// or more lines and then "end". Numbers are decimal, byte strings hex ('-' for empty).
//
//   crc HEX                               -> crc value
//   report NODE FLAGS SEQ BSEQ BLOCAL SKEW T0 C0 D0 T1 C1 D1 (SIG X Y W H A)*  -> payload hex
//   status NODE FLAGS SEQ MAJ MIN UP RAM PIXY RESET SENT FAIL BEACONS PERR PFRAMES -> hex
//   beacon NODE FLAGS SEQ GMS KF RP SLOT SLEN SYNC LAT -> payload hex
//   parse_beacon HEX                      -> "ok <the beacon fields>" or "err CODE"
//   slot NODE (beacon fields as above)     -> slot offset
//   tx FRAME_ID OPTIONS HEX                -> the escaped 0x10 frame to the coordinator
//   rx HEX                                 -> "frame TYPE HEX" per frame, then
//                                             "stats CHECKSUM_ERRORS OVERSIZE RESYNCS"
//   pixy HEX [BUDGET]                      -> a CMUcam5 stream: "frame N DROPPED (SIG X Y W H A)*"
//                                             per frame, then "errors N frames N type T"
//   pixy2 HEX...                           -> a Pixy2 that answers the client's requests with
//                                             these answers in turn, 4 polls a ms: "req TYPE" per
//                                             request, "frame ..." per frame, then
//                                             "errors N frames N busy N type T"
//   swap FIRST SWAP_MS END_MS CMU_HEX VERSION_HEX BLOCKS_HEX
//                                         -> cameras swapped at SWAP_MS (FIRST: "pixy2", "cmucam5"
//                                             or "none" before, the other after; "none" after
//                                             "pixy2" when FIRST is "unplug"): the CMUcam5 sends
//                                             CMU_HEX over and over, the Pixy2 answers every
//                                             getVersion with VERSION_HEX and every getBlocks with
//                                             BLOCKS_HEX. "type T MS" at each change of the
//                                             client's camera type, then "frames N" at END_MS
//   clock_reset
//   clock_beacon L G FINE LATVALID LAT_US  -> "L G SKEW PAIRS"
//   clock_now L                            -> T
//   interp TPREV TNEW K NPREV (SIG X Y W H A)* NCUR (SIG X Y W H A)* -> "ok ..." or "none"
//   vision NODE SEQ N (RANGE BEARING)*     -> VisionReport payload hex
//   marker PIXY_TYPE FOCAL_DPX SIG X Y W H A -> "RANGE BEARING" or "none"
// A "pixy" or "pixy2" frame with node markers is followed by "markers N (SIG X Y W H A)*".
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <sstream>
#include <string>
#include <vector>

#include "node.h"
#include "node_clock.h"
#include "pixy.h"
#include "wire.h"
#include "xbee.h"

using namespace wmsn;

namespace {

std::vector<uint8_t> from_hex(const std::string& s) {
  std::vector<uint8_t> out;
  if (s == "-") return out;
  for (size_t i = 0; i + 1 < s.size(); i += 2) out.push_back(static_cast<uint8_t>(strtoul(s.substr(i, 2).c_str(), 0, 16)));
  return out;
}

void print_hex(const uint8_t* p, size_t n) {
  for (size_t i = 0; i < n; ++i) printf("%02x", p[i]);
  if (n == 0) printf("-");
}

long long num(std::istringstream& in) {
  long long v = 0;
  in >> v;
  return v;
}

PixyBlock read_block(std::istringstream& in) {
  PixyBlock b;
  b.signature = static_cast<uint16_t>(num(in));
  b.x = static_cast<uint16_t>(num(in));
  b.y = static_cast<uint16_t>(num(in));
  b.width = static_cast<uint16_t>(num(in));
  b.height = static_cast<uint16_t>(num(in));
  b.angle = static_cast<int16_t>(num(in));
  return b;
}

void print_block(const PixyBlock& b) {
  printf(" %u %u %u %u %u %d", b.signature, b.x, b.y, b.width, b.height, b.angle);
}

Beacon read_beacon(std::istringstream& in) {
  Beacon b;
  b.node_id = static_cast<uint8_t>(num(in));
  b.flags = static_cast<uint8_t>(num(in));
  b.beacon_seq = static_cast<uint16_t>(num(in));
  b.gateway_time_ms = static_cast<uint32_t>(num(in));
  b.keyframe_period_ms = static_cast<uint16_t>(num(in));
  b.report_period_ms = static_cast<uint16_t>(num(in));
  b.slot_offset_ms = static_cast<uint16_t>(num(in));
  b.slot_length_ms = static_cast<uint16_t>(num(in));
  b.sync_period_ms = static_cast<uint16_t>(num(in));
  b.latency_us = static_cast<uint16_t>(num(in));
  return b;
}

// The PIXY client reads words through an SPI callback; the driver plays the bytes given.
std::vector<uint8_t> spi_bytes;
size_t spi_pos;
uint8_t spi_play(uint8_t) { return spi_pos < spi_bytes.size() ? spi_bytes[spi_pos++] : 0; }

// A CMUcam5 that sends the same stream over and over (its frames, forever).
uint8_t spi_loop_play(uint8_t) {
  if (spi_bytes.empty()) return 0;
  const uint8_t b = spi_bytes[spi_pos];
  spi_pos = (spi_pos + 1) % spi_bytes.size();
  return b;
}

// A scripted Pixy2: each complete request (ae c1 type len payload) the client sends makes the
// next answer the bytes clocked out from the following transfer on; otherwise 0x00.
std::vector<std::vector<uint8_t> > p2_answers;
size_t p2_next;
std::vector<uint8_t> p2_reply;
size_t p2_reply_pos;
uint8_t p2_prev_out;
int p2_req_state;  // 0 seek sync, 1 type, 2 length, 3 payload
uint8_t p2_req_type;
uint8_t p2_req_left;
bool p2_by_type;  // answer by request type (swap runs) instead of in turn
uint8_t pixy2_play(uint8_t out) {
  const uint8_t reply = p2_reply_pos < p2_reply.size() ? p2_reply[p2_reply_pos++] : 0;
  bool complete = false;
  switch (p2_req_state) {
    case 0:
      if (p2_prev_out == 0xAE && out == 0xC1) p2_req_state = 1;
      break;
    case 1:
      p2_req_type = out;
      p2_req_state = 2;
      break;
    case 2:
      p2_req_left = out;
      p2_req_state = out ? 3 : 0;
      complete = out == 0;
      break;
    case 3:
      if (--p2_req_left == 0) {
        p2_req_state = 0;
        complete = true;
      }
      break;
  }
  p2_prev_out = p2_req_state == 0 && !complete ? out : 0;
  if (complete) {
    if (p2_by_type) {
      p2_reply = p2_req_type == 0x0E ? p2_answers[0] : p2_answers[1];
    } else {
      printf("req %02x\n", p2_req_type);
      p2_reply = p2_next < p2_answers.size() ? p2_answers[p2_next++] : std::vector<uint8_t>();
    }
    p2_reply_pos = 0;
  }
  return reply;
}

void reset_pixy2_play(bool by_type) {
  p2_by_type = by_type;
  p2_next = 0;
  p2_reply.clear();
  p2_reply_pos = 0;
  p2_prev_out = 0;
  p2_req_state = 0;
}

// The camera on the bus in a `swap` run: 0 none, 1 CMUcam5, 2 Pixy2.
int attached;
uint8_t swap_play(uint8_t out) {
  if (attached == 1) return spi_loop_play(out);
  if (attached == 2) return pixy2_play(out);
  return 0;
}

void print_frame(const PixyClient& pixy) {
  printf("frame %u %u", pixy.count(), pixy.dropped());
  for (uint8_t i = 0; i < pixy.count(); ++i) print_block(pixy.block(i));
  printf("\n");
  if (pixy.marker_count() == 0) return;
  printf("markers %u", pixy.marker_count());
  for (uint8_t i = 0; i < pixy.marker_count(); ++i) print_block(pixy.marker(i));
  printf("\n");
}

}  // namespace

int main() {
  NodeClock clock;
  std::string line;
  char buf[65536];
  while (fgets(buf, sizeof(buf), stdin)) {
    std::istringstream in(buf);
    std::string cmd;
    in >> cmd;
    if (cmd == "crc") {
      std::string h;
      in >> h;
      std::vector<uint8_t> d = from_hex(h);
      printf("%u\n", crc16_ccitt(d.data(), d.size()));
    } else if (cmd == "report") {
      ReportFields r;
      r.node_id = static_cast<uint8_t>(num(in));
      r.flags = static_cast<uint8_t>(num(in));
      r.seq = static_cast<uint16_t>(num(in));
      r.beacon_seq = static_cast<uint16_t>(num(in));
      r.beacon_local_ms = static_cast<uint32_t>(num(in));
      r.skew_ppm = static_cast<int16_t>(num(in));
      for (int k = 0; k < 2; ++k) {
        r.kf[k].time_ms = static_cast<uint32_t>(num(in));
        r.kf[k].count = static_cast<uint8_t>(num(in));
        r.kf[k].dropped = static_cast<uint8_t>(num(in));
      }
      for (int k = 0; k < 2; ++k)
        for (int i = 0; i < r.kf[k].count && i < WMSN_BLOCKS_PER_KEYFRAME; ++i) r.kf[k].blocks[i] = read_block(in);
      uint8_t out[WMSN_DETECTION_REPORT_SIZE];
      pack_detection_report(r, out);
      print_hex(out, sizeof(out));
      printf("\n");
    } else if (cmd == "status") {
      StatusFields s;
      s.node_id = static_cast<uint8_t>(num(in));
      s.flags = static_cast<uint8_t>(num(in));
      s.seq = static_cast<uint16_t>(num(in));
      s.fw_major = static_cast<uint8_t>(num(in));
      s.fw_minor = static_cast<uint8_t>(num(in));
      s.uptime_ms = static_cast<uint32_t>(num(in));
      s.free_ram = static_cast<uint16_t>(num(in));
      s.pixy_type = static_cast<uint8_t>(num(in));
      s.reset_cause = static_cast<uint8_t>(num(in));
      s.reports_sent = static_cast<uint16_t>(num(in));
      s.tx_failures = static_cast<uint16_t>(num(in));
      s.beacons_received = static_cast<uint16_t>(num(in));
      s.pixy_errors = static_cast<uint16_t>(num(in));
      s.pixy_frames = static_cast<uint16_t>(num(in));
      uint8_t out[WMSN_NODE_STATUS_SIZE];
      pack_node_status(s, out);
      print_hex(out, sizeof(out));
      printf("\n");
    } else if (cmd == "beacon") {
      Beacon b = read_beacon(in);
      uint8_t out[WMSN_SYNC_BEACON_SIZE];
      pack_sync_beacon(b, out);
      print_hex(out, sizeof(out));
      printf("\n");
    } else if (cmd == "parse_beacon") {
      std::string h;
      in >> h;
      std::vector<uint8_t> d = from_hex(h);
      Beacon b;
      BeaconResult res = parse_sync_beacon(d.data(), static_cast<uint8_t>(d.size() > 255 ? 255 : d.size()), &b);
      if (res != BEACON_OK) {
        printf("err %d\n", res);
      } else {
        printf("ok %u %u %u %u %u %u %u %u %u %u\n", b.node_id, b.flags, b.beacon_seq, b.gateway_time_ms,
               b.keyframe_period_ms, b.report_period_ms, b.slot_offset_ms, b.slot_length_ms,
               b.sync_period_ms, b.latency_us);
      }
    } else if (cmd == "slot") {
      uint8_t node = static_cast<uint8_t>(num(in));
      Beacon b = read_beacon(in);
      printf("%u\n", beacon_slot_for(b, node));
    } else if (cmd == "tx") {
      uint8_t fid = static_cast<uint8_t>(num(in));
      uint8_t opt = static_cast<uint8_t>(num(in));
      std::string h;
      in >> h;
      std::vector<uint8_t> d = from_hex(h);
      XbeeTx tx;
      if (!tx.transmit_to_coordinator(fid, opt, d.data(), static_cast<uint8_t>(d.size()))) {
        printf("refused\n");
      } else {
        // Pump in small, uneven chunks, as the sketch does against Serial's TX buffer.
        uint8_t chunk[7];
        uint8_t room = 1;
        while (!tx.idle()) {
          uint8_t n = tx.pump(chunk, room);
          print_hex(chunk, n);
          room = static_cast<uint8_t>(room % 7 + 1);
        }
        printf("\n");
      }
    } else if (cmd == "rx") {
      std::string h;
      in >> h;
      std::vector<uint8_t> d = from_hex(h);
      XbeeRx rx;
      XbeeFrame f;
      for (size_t i = 0; i < d.size(); ++i) {
        if (rx.feed(d[i], &f)) {
          printf("frame %u ", f.type);
          print_hex(f.data, f.len);
          XbeeRxPacket p;
          XbeeTxStatus s;
          uint8_t m;
          if (xbee_parse_rx_packet(f, &p)) {
            printf(" rx ");
            print_hex(p.src64, 8);
            printf(" %u %u ", p.src16, p.options);
            print_hex(p.rf, p.rf_len);
          } else if (xbee_parse_tx_status(f, &s)) {
            printf(" status %u %u %u %u %u", s.frame_id, s.dest16, s.retries, s.delivery, s.discovery);
          } else if (xbee_parse_modem_status(f, &m)) {
            printf(" modem %u", m);
          }
          printf("\n");
        }
      }
      printf("stats %u %u %u\n", rx.checksum_errors(), rx.oversize_frames(), rx.resyncs());
    } else if (cmd == "pixy") {
      std::string h;
      in >> h;
      spi_bytes = from_hex(h);
      spi_pos = 0;
      // Polled a word at a time, or with BUDGET as the node polls (a call per 0.25 ms, so the
      // client also probes for a Pixy2 while it has not recognised the camera).
      long long budget = 0;
      in >> budget;
      PixyClient pixy(spi_play);
      for (uint32_t t = 0; spi_pos < spi_bytes.size(); ++t) {
        if (pixy.poll(budget > 0 ? static_cast<uint8_t>(budget) : 1, budget > 0 ? t / 4 : 0))
          print_frame(pixy);
      }
      // Trailing idle words end the last frame, as the camera's idle output does.
      for (int i = 0; i < 2; ++i) {
        if (pixy.feed_word(0)) print_frame(pixy);
      }
      printf("errors %u frames %u type %u\n", pixy.checksum_errors(), pixy.frames(),
             pixy.camera_type());
    } else if (cmd == "pixy2") {
      p2_answers.clear();
      std::string h;
      while (in >> h) p2_answers.push_back(from_hex(h));
      reset_pixy2_play(false);
      PixyClient pixy(pixy2_play);
      // Four polls per millisecond (the node's loop makes more) until every answer has been
      // asked for and read, plus the client's answer timeout; at most 10 s.
      uint32_t quiet = 0;
      for (uint32_t t = 0; t < 40000 && quiet <= 4u * (PixyClient::ANSWER_MS + 1); ++t) {
        if (pixy.poll(16, t / 4)) print_frame(pixy);
        const bool done = p2_next == p2_answers.size() && p2_reply_pos >= p2_reply.size();
        quiet = done ? quiet + 1 : 0;
      }
      printf("errors %u frames %u busy %u type %u\n", pixy.checksum_errors(), pixy.frames(),
             pixy.busy_answers(), pixy.camera_type());
    } else if (cmd == "swap") {
      std::string first, cmu, version, blocks;
      in >> first;
      const uint32_t swap_ms = static_cast<uint32_t>(num(in));
      const uint32_t end_ms = static_cast<uint32_t>(num(in));
      in >> cmu >> version >> blocks;
      spi_bytes = from_hex(cmu);
      spi_pos = 0;
      p2_answers.clear();
      p2_answers.push_back(from_hex(version));
      p2_answers.push_back(from_hex(blocks));
      reset_pixy2_play(true);
      const int before = first == "pixy2" || first == "unplug" ? 2 : first == "cmucam5" ? 1 : 0;
      const int after = first == "unplug" ? 0 : before == 2 ? 1 : 2;
      PixyClient pixy(swap_play);
      uint8_t type = pixy.camera_type();
      for (uint32_t t = 0; t < 4u * end_ms; ++t) {  // four polls a millisecond
        attached = t < 4u * swap_ms ? before : after;
        pixy.poll(16, t / 4);
        if (pixy.camera_type() != type) {
          type = pixy.camera_type();
          printf("type %u %u\n", type, t / 4);
        }
      }
      printf("frames %u\n", pixy.frames());
    } else if (cmd == "clock_reset") {
      clock = NodeClock();
      printf("ok\n");
    } else if (cmd == "clock_beacon") {
      uint32_t l = static_cast<uint32_t>(num(in));
      uint32_t g = static_cast<uint32_t>(num(in));
      bool fine = num(in) != 0;
      bool lat_valid = num(in) != 0;
      uint16_t lat = static_cast<uint16_t>(num(in));
      clock.apply_beacon(l, g, fine, lat_valid, lat);
      printf("%u %u %d %u\n", clock.anchor_local(), clock.anchor_gateway(), clock.skew_ppm(), clock.pairs());
    } else if (cmd == "clock_now") {
      printf("%u\n", clock.now(static_cast<uint32_t>(num(in))));
    } else if (cmd == "interp") {
      uint32_t tp = static_cast<uint32_t>(num(in));
      uint32_t tn = static_cast<uint32_t>(num(in));
      uint32_t K = static_cast<uint32_t>(num(in));
      PixyBlock prev[WMSN_BLOCKS_PER_KEYFRAME], cur[WMSN_BLOCKS_PER_KEYFRAME], out[WMSN_BLOCKS_PER_KEYFRAME];
      uint8_t np = static_cast<uint8_t>(num(in));
      for (uint8_t i = 0; i < np; ++i) prev[i] = read_block(in);
      uint8_t nc = static_cast<uint8_t>(num(in));
      for (uint8_t i = 0; i < nc; ++i) cur[i] = read_block(in);
      if (interpolate_key_frame(prev, np, tp, cur, nc, tn, K, out)) {
        printf("ok");
        for (uint8_t i = 0; i < nc; ++i) print_block(out[i]);
        printf("\n");
      } else {
        printf("none\n");
      }
    } else if (cmd == "vision") {
      VisionFields v;
      v.node_id = static_cast<uint8_t>(num(in));
      v.seq = static_cast<uint16_t>(num(in));
      v.count = static_cast<uint8_t>(num(in));
      for (uint8_t i = 0; i < v.count && i < WMSN_MARKERS_PER_FRAME; ++i) {
        v.entries[i].range_mm = static_cast<uint16_t>(num(in));
        v.entries[i].bearing = static_cast<int16_t>(num(in));
      }
      uint8_t out[WMSN_DETECTION_REPORT_SIZE];
      pack_vision_report(v, out);
      print_hex(out, vision_report_size(v.count > WMSN_MARKERS_PER_FRAME ? WMSN_MARKERS_PER_FRAME : v.count));
      printf("\n");
    } else if (cmd == "marker") {
      const uint8_t type = static_cast<uint8_t>(num(in));
      const uint16_t focal = static_cast<uint16_t>(num(in));
      const PixyBlock b = read_block(in);
      VisionEntry e;
      if (marker_observation(b, type, focal, &e))
        printf("%u %d\n", e.range_mm, e.bearing);
      else
        printf("none\n");
    } else if (!cmd.empty()) {
      printf("error unknown command %s\n", cmd.c_str());
    }
    printf("end\n");
    fflush(stdout);
  }
  return 0;
}
