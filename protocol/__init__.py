"""The wire: XBee API frames and the application messages (sans-IO, standard library only)."""
