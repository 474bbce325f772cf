"""encode_event: the strict first pass and the non-finite walk give the same bytes.

The reference is the encoding as it was before the strict first pass: every record walked
(`_finite`), then encoded with allow_nan=False. Records with and without NaN/Infinity, nested
dicts, lists and tuples, non-ASCII text.
"""

from __future__ import annotations

import json
import math
from typing import Any

from hypothesis import example, given
from hypothesis import strategies as st

from gateway.io.json_records import _finite, encode_event


def _walked(record: Any) -> bytes:
    return json.dumps(
        _finite(record), separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def _strict_loads(data: bytes) -> Any:
    def refuse(name: str) -> Any:
        raise AssertionError(f"{name} in the encoding")

    return json.loads(data, parse_constant=refuse)


_scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
)
_values = st.recursive(
    _scalars,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.lists(inner, max_size=4).map(tuple)
        | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=24,
)
_POSE = {
    "type": "pose",
    "robot": 1,
    "t": 2.000627,
    "position": [2.676902, 2.737216, 0.749544],
    "reproj_rms_px": 0.3706,
    "covariance": [[7.5e-05, -1.1e-05, -1.0e-05], [-1.1e-05, 1.0e-04, -1.8e-05], [0.0] * 3],
    "note": "é ü",
}


@given(_values)
@example(_POSE)
@example({**_POSE, "reproj_rms_px": math.nan})
@example({**_POSE, "position": (math.inf, -math.inf, 1.0)})
@example({"views": [{"sigma": math.nan}, {"sigma": 0.5}], "t": 1.0})
def test_same_bytes_as_the_walk(record: Any) -> None:
    got = encode_event(record)
    assert got == _walked(record)
    _strict_loads(got)


@given(st.dictionaries(st.text(max_size=6), st.floats(), min_size=1, max_size=6))
def test_non_finite_become_null_and_finite_stay(record: dict[str, float]) -> None:
    decoded = _strict_loads(encode_event(record))
    assert list(decoded) == list(record)
    for key, value in record.items():
        assert decoded[key] == (value if math.isfinite(value) else None)
