"""Fine-mode key-frame interpolation of the emulator's node model (SPEC.md 5.3) against exact
rationals: every interpolated coordinate is the exact value rounded half away from zero, so a
block moving left or up is rounded exactly as its mirror image moving right or down.

The firmware's C++ is checked against this same function in tests/firmware/test_firmware_host.py.
"""

from __future__ import annotations

from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.emulator.node import interpolate, rdiv
from protocol import layout as L
from protocol.messages import Block

SEEDED = settings(max_examples=400, deadline=None, derandomize=True)
spans = st.integers(1, L.INTERP_MAX_GAP_MS)


def _round_half_away(q: Fraction) -> int:
    """The integer nearest q; an exact half goes away from zero."""
    n = int(abs(q) + Fraction(1, 2))  # int() floors here: abs(q) + 1/2 > 0
    return n if q >= 0 else -n


def _interp_one(
    prev_xy: tuple[int, int], new_xy: tuple[int, int], t_prev: int, span: int, part: int
) -> tuple[int, int]:
    """(x, y) of one block read at xy_new, interpolated to K = t_prev + part from xy_prev."""
    prev = [Block(3, *prev_xy, 10, 12, 5)]
    cur = [Block(3, *new_xy, 11, 13, -7)]
    out = interpolate(prev, t_prev, cur, t_prev + span, t_prev + part)
    assert out is not None
    (b,) = out
    assert (b.signature, b.width, b.height, b.angle) == (3, 11, 13, -7)  # from the new frame
    return b.x, b.y


@pytest.mark.slow
@SEEDED
@given(
    x0=st.integers(0, 319),
    y0=st.integers(0, 199),
    x1=st.integers(0, 319),
    y1=st.integers(0, 199),
    span=spans,
    part_frac=st.fractions(0, 1),
    t_prev=st.integers(0, 100_000),
)
def test_interpolated_coordinate_is_the_exact_value_rounded_half_away_from_zero(
    x0: int, y0: int, x1: int, y1: int, span: int, part_frac: Fraction, t_prev: int
) -> None:
    part = int(part_frac * span)  # K - T_prev: 0 <= part <= span, as T_prev < K <= T_new
    x, y = _interp_one((x0, y0), (x1, y1), t_prev, span, part)
    exact_dx = Fraction((x1 - x0) * part, span)
    exact_dy = Fraction((y1 - y0) * part, span)
    assert (x, y) == (x0 + _round_half_away(exact_dx), y0 + _round_half_away(exact_dy))


@st.composite
def mirrored_motion(draw: st.DrawFn) -> tuple[int, int]:
    """(base, d) with base - d and base + d both on the 320 px wide image."""
    d = draw(st.integers(-159, 159))
    return draw(st.integers(abs(d), 319 - abs(d))), d


@SEEDED
@given(motion=mirrored_motion(), y=st.integers(0, 199), span=spans, part=st.integers(0, 45))
def test_negated_motion_gives_the_negated_offset(
    motion: tuple[int, int], y: int, span: int, part: int
) -> None:
    base, d = motion
    part = min(part, span)
    right, _ = _interp_one((base, y), (base + d, y), 0, span, part)
    left, _ = _interp_one((base, y), (base - d, y), 0, span, part)
    assert right - base == -(left - base)
    dy = d % 100  # y: base 100 +- dy stays on the 200 px high image
    _, down = _interp_one((y % 320, 100), (y % 320, 100 + dy), 0, span, part)
    _, up = _interp_one((y % 320, 100), (y % 320, 100 - dy), 0, span, part)
    assert down - 100 == -(up - 100)


def test_rounding_examples_for_motion_left_and_right() -> None:
    # x moves by d over a 4 ms span; K is 1 ms after T_prev: the exact offset is d / 4.
    # d = -3: -0.75 -> -1 (the old `(n + h) / span` truncated toward zero gave 0);
    # d = -2: exactly -0.5 -> -1, the mirror of +0.5 -> +1; d = -1: -0.25 -> 0.
    got = {d: _interp_one((100, 50), (100 + d, 50), 1000, 4, 1)[0] - 100 for d in range(-3, 4)}
    assert got == {-3: -1, -2: -1, -1: 0, 0: 0, 1: 0, 2: 1, 3: 1}
    # An odd span has no exact halves. 45 ms span, K 1 ms after T_prev, y moves by d:
    # d = -23: -0.511 -> -1; d = -22: -0.489 -> 0; d = -45: -1 exactly (the old rule gave 0).
    assert _interp_one((7, 100), (7, 77), 0, 45, 1) == (7, 99)
    assert _interp_one((7, 100), (7, 78), 0, 45, 1) == (7, 100)
    assert _interp_one((7, 100), (7, 55), 0, 45, 1) == (7, 99)


@pytest.mark.slow
def test_mean_rounding_error_of_leftward_motion_mirrors_rightward() -> None:
    # Every (span, part) the node can meet, motion of 1..40 px either way: the mean error
    # against the exact value is the same size and opposite sign for the two directions, and
    # small (only exact halves, rounded away from zero, contribute to it). The old rule's mean
    # error for leftward motion was about +0.9 px.
    err = {-1: Fraction(0), 1: Fraction(0)}
    count = 0
    for span in range(1, L.INTERP_MAX_GAP_MS + 1):
        for part in range(span + 1):
            for d in range(1, 41):
                count += 1
                for sign in (-1, 1):
                    x, _ = _interp_one((160, 100), (160 + sign * d, 100), 0, span, part)
                    err[sign] += x - (160 + Fraction(sign * d * part, span))
    assert err[-1] == -err[1]
    assert 0 < err[1] / count < Fraction(1, 50)


@pytest.mark.slow
@SEEDED
@given(num=st.integers(-(2**30), 2**30), den=spans)
def test_rdiv_is_round_half_away_from_zero(num: int, den: int) -> None:
    assert rdiv(num, den) == _round_half_away(Fraction(num, den))
    assert rdiv(-num, den) == -rdiv(num, den)
