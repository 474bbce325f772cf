"""XBee API frames (Zigbee / S2 / S2C / XBee 3): typed frames, encoder and a streaming decoder.

Sans-IO: nothing here reads a port, a clock or a file. Bytes go in, typed frames come out, and
typed frames go in, bytes come out. Three modules, one job each (the split h11 uses):

- ``frames``: each frame type declared once (type code, fields with wire form and meaning);
  from the declaration come the frozen, slotted classes, their checks and ``frame_data()``.
- ``codec``: checksum, AP=2 escaping, ``encode_frame``, ``parse_frame_data`` and the fast
  parsers generated from the declarations.
- ``decoder``: ``FrameDecoder``, the streaming decoder (any chunking, never raises, every
  byte accounted for).

Any other frame type decodes to ``UnknownFrame``, which keeps its bytes. A known type whose
frame data has the wrong size for its fields makes ``parse_frame_data`` raise ``FrameError``;
the streaming decoder instead counts it in ``stats.parse_errors`` and returns it as an
``UnknownFrame``, so nothing that passed the checksum is dropped silently.

Adding a frame type: declare it in ``frames`` (a class with ``@frame_type(code)`` and its
annotated fields, in the order of the Digi guide's table) and add it to the ``Frame`` union
there; its constructor checks, encoder and parsers follow. Write a test vector for it in
tests/protocol/test_xbee_vectors.py and, where digi-xbee knows the type, an oracle case.
"""

from protocol.xbee import codec, decoder, frames
from protocol.xbee.codec import *  # noqa: F403
from protocol.xbee.codec import _PARSERS as _PARSERS
from protocol.xbee.decoder import *  # noqa: F403
from protocol.xbee.frames import *  # noqa: F403

__all__ = frames.__all__ + codec.__all__ + decoder.__all__
