"""Puts tests/ on sys.path (pytest's prepend import mode), so every test folder can import
the shared helpers here, such as live_gateway; sets how hypothesis runs; and marks the
firmware tests `slow`.

Hypothesis profiles:

- ``ci`` (the default, and what ``bash scripts/test`` runs): derandomized, so every run of a
  property draws the same examples (seeded from the test's own name), and no example database,
  so a failure seen on one machine is not replayed on another from a local ``.hypothesis/``.
- ``random``: a random seed each run (or the one given), as many examples as ``ci``; the
  check that no property depends on its seed is twenty of these in a row::

      for s in $(seq 1 20); do .venv/bin/python -m pytest -q -p no:cacheprovider \
          --hypothesis-profile=random --hypothesis-seed=$s tests/protocol || break; done

- ``explore``: random seeds and 10x the examples, to look for new failures::

      .venv/bin/python -m pytest --hypothesis-profile=explore tests/protocol

``--hypothesis-seed`` only matters under ``random`` and ``explore``; ``ci`` ignores it by design.
"""

from __future__ import annotations

import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("random", derandomize=False, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False, max_examples=1000, print_blob=True)
settings.load_profile("ci")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Firmware tests (the AVR build and simavr runs) are also `slow`: the fast loop,
    `pytest -m "not slow"`, leaves them out (docs/architecture.md, "Tests")."""
    for item in items:
        if item.get_closest_marker("firmware") is not None:
            item.add_marker(pytest.mark.slow)
