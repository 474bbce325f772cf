"""The wire: XBee API frames and the application messages (sans-IO, standard library only).

- `protocol.layout`: every protocol fact, declared once (message byte layouts with field
  ranges, type codes, flag bits, XBee addresses and baud codes, node-behaviour constants).
- `protocol.messages`: the application messages (typed classes, `encode`, `decode`).
- `protocol.xbee`: XBee API frames (declarations, codec, streaming decoder).
- `protocol.pixy`: the PIXY cameras' SPI protocols (what the firmware reads).
- `protocol.gen_header`: writes the firmware's C header from `protocol.layout`.

The package itself re-exports `protocol.xbee`'s names.
"""

from protocol import xbee
from protocol.xbee import *  # noqa: F403

__all__ = xbee.__all__
