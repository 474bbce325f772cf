"""Byte layouts of the application messages, declared once.

Every message in `protocol.messages` is described here as a table of fields with a
struct format code each. From these tables come the `struct.Struct` objects the codec
uses, the offsets that SPEC.md lists, and the C header the firmware includes
(`python -m protocol.gen_header`), so the three cannot disagree.

All multi-byte fields are big-endian ("network order", like the XBee frame fields
around them). The firmware writes and reads them byte by byte, so the AVR's own
little-endian order never matters.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

_SIZES = {"B": 1, "b": 1, "H": 2, "h": 2, "I": 4, "i": 4}


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One fixed-width field: `name`, struct code, a one-line meaning for SPEC.md, and the
    range of values a message may carry (`lo`, `hi`; by default all the code can hold)."""

    name: str
    code: str
    doc: str
    lo: int | None = None
    hi: int | None = None

    @property
    def size(self) -> int:
        return _SIZES[self.code]

    @property
    def range(self) -> tuple[int, int]:
        """(lowest, highest) allowed value."""
        bits = 8 * self.size
        full = (
            (-(1 << (bits - 1)), (1 << (bits - 1)) - 1)
            if self.code.islower()
            else (0, (1 << bits) - 1)
        )
        return (full[0] if self.lo is None else self.lo, full[1] if self.hi is None else self.hi)


@dataclass(frozen=True, slots=True)
class Layout:
    """A run of fixed-width fields starting at byte 0 of `name`."""

    name: str
    c_prefix: str
    fields: tuple[FieldSpec, ...]

    @property
    def fmt(self) -> str:
        return ">" + "".join(f.code for f in self.fields)

    @property
    def size(self) -> int:
        return sum(f.size for f in self.fields)

    def offsets(self) -> dict[str, int]:
        out: dict[str, int] = {}
        pos = 0
        for f in self.fields:
            out[f.name] = pos
            pos += f.size
        return out

    def struct(self) -> struct.Struct:
        return struct.Struct(self.fmt)

    def field(self, name: str) -> FieldSpec:
        """The field called `name` (KeyError if there is none)."""
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"{self.name} has no field {name!r}")


@dataclass(frozen=True, slots=True)
class BitField:
    """One field of a packed word (a block's geometry, a nibble): `name`, width in `bits`,
    two's complement (`signed`) or not, and a one-line meaning for SPEC.md."""

    name: str
    bits: int
    signed: bool
    doc: str

    @property
    def range(self) -> tuple[int, int]:
        if self.signed:
            return (-(1 << (self.bits - 1)), (1 << (self.bits - 1)) - 1)
        return (0, (1 << self.bits) - 1)


def _f(name: str, code: str, doc: str, lo: int | None = None, hi: int | None = None) -> FieldSpec:
    return FieldSpec(name, code, doc, lo, hi)


# --- XBee facts (Digi XBee Zigbee user guide) -------------------------------------------
BROADCAST64 = 0x000000000000FFFF  # 64-bit destination: every node of the PAN
COORDINATOR64 = 0x0000000000000000  # 64-bit destination: the coordinator
UNKNOWN16 = 0xFFFE  # 16-bit destination: not known, the radio discovers it
# ATBD parameter -> baud (Digi's table); larger BD values are the baud itself
BAUD_RATES = {
    0: 1200,
    1: 2400,
    2: 4800,
    3: 9600,
    4: 19200,
    5: 38400,
    6: 57600,
    7: 115200,
    8: 230400,
}
BAUD_CODES = {baud: code for code, baud in BAUD_RATES.items()}  # baud -> ATBD parameter


def baud_from_bd(bd: int) -> int:
    """The baud an ATBD parameter value stands for (codes 0..8, else the baud itself)."""
    return BAUD_RATES.get(bd, bd)


# --- message type codes (byte 0 of every payload) -------------------------------------
MSG_DETECTION_REPORT = 0x01
MSG_SYNC_BEACON = 0x02
MSG_RANGING_REPORT = 0x03
MSG_VISION_REPORT = 0x04
MSG_NODE_STATUS = 0x05

# Current version of each message (byte 1). A higher version decodes to UnknownMessage.
VERSION = 1

CRC_SIZE = 2
MAX_RF_PAYLOAD = 84  # Zigbee unicast without APS encryption (XBee 3 guide)

# --- DetectionReport: exactly 72 bytes ------------------------------------------------
BLOCKS_PER_KEYFRAME = 3  # two robots plus one spare (SPEC.md section 3.1)
KEYFRAMES_PER_REPORT = 2
BLOCK_SIZE = 8

DETECTION_HEADER = Layout(
    "DetectionReport header",
    "WMSN_DR",
    (
        _f("type", "B", "message type, 0x01"),
        _f("version", "B", "layout version, 1"),
        _f("node_id", "B", "sender's node id, 1..254", 1, 254),
        _f("flags", "B", "status flags (DR_FLAG_*)"),
        _f("seq", "H", "report sequence number, +1 per report, wraps"),
        _f("beacon_seq", "H", "sequence number of the sync beacon in effect"),
        _f("beacon_local_ms", "I", "node's local millis() when it received that beacon"),
        _f("skew_ppm", "h", "rate correction the node applies (fine mode), ppm; 0 in coarse mode"),
        _f("kf0_time_ms", "I", "key frame 0 timestamp, gateway time (ms), as the node claims it"),
        _f("kf1_delta_ms", "H", "key frame 1 timestamp minus key frame 0 timestamp (ms)"),
        _f(
            "counts",
            "B",
            "blocks in key frame 0 (high nibble) and 1 (low nibble), 0..3 each",
            0,
            0x33,
        ),
        _f(
            "dropped",
            "B",
            "blocks seen but not sent, key frame 0 (high) / 1 (low), saturating at 15",
        ),
    ),
)
BLOCK = Layout(
    "PIXY block",
    "WMSN_BLOCK",
    (
        _f("signature", "H", "PIXY signature 1..7, or an octal colour code (> 7)", 1),
        _f("packed_hi", "H", "bits 47..32 of the packed geometry word (see SPEC.md)"),
        _f("packed_lo", "I", "bits 31..0 of the packed geometry word"),
    ),
)
DETECTION_REPORT_SIZE = (
    DETECTION_HEADER.size + KEYFRAMES_PER_REPORT * BLOCKS_PER_KEYFRAME * BLOCK_SIZE + CRC_SIZE
)
DETECTION_BLOCKS_OFFSET = DETECTION_HEADER.size

DROPPED = BitField("dropped", 4, False, "blocks seen but not sent, saturating (one nibble)")
DROPPED_MAX = (1 << DROPPED.bits) - 1

# Packed geometry word of a block: 48 bits, most significant first.
BLOCK_BITS = (
    BitField("x", 9, False, "block centre, PIXY pixels"),
    BitField("y", 8, False, "block centre, PIXY pixels"),
    BitField("width", 9, False, "pixels"),
    BitField("height", 8, False, "pixels"),
    BitField("angle", 10, True, "colour-code angle, degrees; 0 for plain signatures"),
    BitField("reserved", 4, False, "zero"),
)

DR_FLAG_PIXY_OK = 0x01  # the camera answered within the last key-frame period
DR_FLAG_SYNCED = 0x02  # a beacon was applied within the last SYNC_LOST_BEACONS sync periods
DR_FLAG_FINE = 0x04  # the node applies the fine-mode skew correction
DR_FLAG_KF0_VALID = 0x08  # key frame 0 was sampled (else its fields are zero)
DR_FLAG_KF1_VALID = 0x10  # key frame 1 was sampled
DR_FLAG_KF0_INTERP = 0x20  # key frame 0's blocks were interpolated to its instant (fine mode)
DR_FLAG_KF1_INTERP = 0x40  # key frame 1's blocks were interpolated to its instant
DR_FLAG_FIRST = 0x80  # first report since boot

# --- SyncBeacon: gateway -> node, 24 bytes --------------------------------------------
SYNC_BEACON = Layout(
    "SyncBeacon",
    "WMSN_SB",
    (
        _f("type", "B", "message type, 0x02"),
        _f("version", "B", "layout version, 1"),
        _f("node_id", "B", "addressee, or 0xFF for every node", 1, 255),
        _f("flags", "B", "SB_FLAG_*"),
        _f("beacon_seq", "H", "beacon sequence number, +1 per beacon round, wraps"),
        _f("gateway_time_ms", "I", "gateway time when the gateway wrote the frame (ms)"),
        _f("keyframe_period_ms", "H", "key-frame period, 500 by default", 1),
        _f("report_period_ms", "H", "report period, 1000 by default", 1),
        _f("slot_offset_ms", "H", "start of this node's slot in the report period; 0xFFFF: derive"),
        _f("slot_length_ms", "H", "length of one slot", 1),
        _f("sync_period_ms", "H", "interval between beacons, 5000 by default", 1),
        _f("latency_us", "H", "gateway's estimate of the beacon's one-way latency (us)"),
    ),
)
SYNC_BEACON_SIZE = SYNC_BEACON.size + CRC_SIZE
SB_FLAG_FINE = 0x01  # nodes apply the skew correction (SPEC.md section 5.2)
SB_FLAG_LATENCY = 0x02  # latency_us is valid; fine-mode nodes add it to gateway_time_ms
SB_NODE_BROADCAST = 0xFF
SB_SLOT_DERIVE = 0xFFFF


def slot_for(node_id: int, slot_offset_ms: int, slot_length_ms: int, report_period_ms: int) -> int:
    """The slot offset (ms) a node uses under a beacon (SPEC.md section 4): the beacon's
    `slot_offset_ms`, or when that is SB_SLOT_DERIVE
    `((node_id - 1) mod floor(report_period / slot_length)) * slot_length`."""
    if slot_offset_ms != SB_SLOT_DERIVE:
        return slot_offset_ms
    slots = max(1, report_period_ms // slot_length_ms)
    return ((node_id - 1) % slots) * slot_length_ms


# --- RangingReport: node -> gateway, variable ------------------------------------------
RANGING_HEADER = Layout(
    "RangingReport header",
    "WMSN_RR",
    (
        _f("type", "B", "message type, 0x03"),
        _f("version", "B", "layout version, 1"),
        _f("node_id", "B", "the measuring node", 1, 254),
        _f("part", "B", "part index (high nibble) and part count (low nibble)"),
        _f("seq", "H", "measurement round; all parts of one round share it"),
        _f("count", "B", "number of entries that follow"),
    ),
)
RANGING_ENTRY = Layout(
    "RangingReport entry",
    "WMSN_RR_ENTRY",
    (
        _f("neighbour", "B", "neighbour's node id", 1, 254),
        _f("distance_mm", "H", "TDoA distance (mm)"),
    ),
)
RANGING_MAX_ENTRIES = (MAX_RF_PAYLOAD - RANGING_HEADER.size - CRC_SIZE) // RANGING_ENTRY.size

# --- VisionReport: node -> gateway, variable -------------------------------------------
ANGLE_SCALE = 10_000  # wire units per radian for bearings and headings
ANGLE_MAX = 31416  # |bearing|, |compass| at most pi in wire units
VISION_HEADER = Layout(
    "VisionReport header",
    "WMSN_VR",
    (
        _f("type", "B", "message type, 0x04"),
        _f("version", "B", "layout version, 1"),
        _f("node_id", "B", "the observing node", 1, 254),
        _f("part", "B", "part index (high nibble) and part count (low nibble)"),
        _f("seq", "H", "observation round; all parts of one round share it"),
        _f("flags", "B", "VR_FLAG_*"),
        _f(
            "compass",
            "h",
            "compass heading, 1e-4 rad, valid when VR_FLAG_COMPASS",
            -ANGLE_MAX,
            ANGLE_MAX,
        ),
        _f("count", "B", "number of entries that follow"),
    ),
)
VISION_ENTRY = Layout(
    "VisionReport entry",
    "WMSN_VR_ENTRY",
    (
        _f("range_mm", "H", "range to the unidentified neighbour (mm)"),
        _f(
            "bearing",
            "h",
            "bearing in the node's own frame, 1e-4 rad, counter-clockwise",
            -ANGLE_MAX,
            ANGLE_MAX,
        ),
    ),
)
VISION_MAX_ENTRIES = (MAX_RF_PAYLOAD - VISION_HEADER.size - CRC_SIZE) // VISION_ENTRY.size
VR_FLAG_COMPASS = 0x01

# --- NodeStatus: node -> gateway, 28 bytes ---------------------------------------------
NODE_STATUS = Layout(
    "NodeStatus",
    "WMSN_NS",
    (
        _f("type", "B", "message type, 0x05"),
        _f("version", "B", "layout version, 1"),
        _f("node_id", "B", "sender's node id", 1, 254),
        _f("flags", "B", "same bits as DetectionReport flags"),
        _f("seq", "H", "status sequence number"),
        _f("fw_major", "B", "firmware version, major"),
        _f("fw_minor", "B", "firmware version, minor"),
        _f("uptime_ms", "I", "local millis() when sent"),
        _f("free_ram", "H", "bytes between heap and stack"),
        _f("pixy_type", "B", "0 none, 1 Pixy (CMUcam5), 2 Pixy2"),
        _f(
            "reset_cause",
            "B",
            "MCUSR at boot (bit 0 power-on, 1 external, 2 brown-out, 3 watchdog)",
        ),
        _f("reports_sent", "H", "DetectionReports handed to the XBee, wraps"),
        _f("tx_failures", "H", "0x8B statuses other than success, wraps"),
        _f("beacons_received", "H", "sync beacons applied, wraps"),
        _f("pixy_errors", "H", "PIXY block checksum errors, wraps"),
        _f("pixy_frames", "H", "PIXY frames read, wraps"),
    ),
)
NODE_STATUS_SIZE = NODE_STATUS.size + CRC_SIZE
PIXY_NONE, PIXY_CMUCAM5, PIXY_PIXY2 = 0, 1, 2

# --- node behaviour constants (SPEC.md section 5) ------------------------------------
DEFAULT_KEYFRAME_PERIOD_MS = 500
DEFAULT_REPORT_PERIOD_MS = 1000
DEFAULT_SYNC_PERIOD_MS = 5000
DEFAULT_SLOT_LENGTH_MS = 100
SKEW_PAIRS = 4  # beacon pairs a fine-mode node keeps
SKEW_LIMIT_PPM = 20_000  # |skew| above this is treated as a bad fit and ignored
SYNC_LOST_BEACONS = 3  # missed beacons before the SYNCED flag drops
PIXY_FRAME_PERIOD_MS = 20  # the PIXY's 50 frames per second
SAMPLE_TOLERANCE_MS = 25  # a claimed timestamp lies in [K, K + this) of its instant K
INTERP_MAX_GAP_MS = 45  # fine mode interpolates only between frames at most this far apart
STATUS_PERIOD_MS = 60_000  # NodeStatus every minute, and at boot
# Node markers (SPEC.md 5.5): a sphere on every node, taught to the PIXY as its own signature.
MARKER_SIGNATURE = 7  # PIXY signature of node markers; never sent in DetectionReports
MARKER_DIAMETER_MM = 100  # diameter of the marker sphere
MARKERS_PER_FRAME = 4  # marker blocks the node keeps per PIXY frame (the largest first)
VISION_PERIOD_MS = 10_000  # a VisionReport at most this often, when markers were seen
VISION_MAX_AGE_MS = 1_000  # markers older than this are not reported
DEFAULT_FOCAL_DPX = 2085  # focal length in 0.1 px: the CMUcam5 lens, 75 degrees over 320 px
BOOT_STATUS_DELAY_MS = 1000  # the boot NodeStatus waits for "joined" at most this long
EMPTY_AFTER_MS = PIXY_FRAME_PERIOD_MS + 2  # no frame by K + this: the key frame saw nothing
RESYNC_LIMIT_MS = 50  # fine mode: |G - T(l)| above this forgets the pairs (SPEC.md 5.2 step 2)
EPOCH_JUMP_BACK_MS = 50  # a beacon moving T back by more restarts the schedule (SPEC.md 5.3)
EPOCH_JUMP_FORWARD_REPORTS = 2  # ... or forward by more than this many report periods

# Every layout above, in the order they are declared (the header and SPEC tests use it).
ALL_LAYOUTS = tuple(v for v in tuple(globals().values()) if isinstance(v, Layout))

assert DETECTION_REPORT_SIZE == 72, DETECTION_REPORT_SIZE
assert DETECTION_REPORT_SIZE <= MAX_RF_PAYLOAD
