"""Puts tests/ on sys.path (pytest's prepend import mode), so every test folder can import
the shared helpers here, such as live_gateway."""
