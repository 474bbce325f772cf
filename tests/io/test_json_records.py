"""encode_event: the strict first pass and the non-finite walk give the same bytes; a
record encoded once (EncodedRecord, the store's add_pose/add_group) sends those bytes.

The reference is the encoding as it was before the strict first pass: every record walked
(`_finite`), then encoded with allow_nan=False. Records with and without NaN/Infinity, nested
dicts, lists and tuples, non-ASCII text.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from gateway.core.events import _matrix
from gateway.io.json_records import EncodedRecord, _finite, encode_event
from gateway.io.store import Store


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
@example({"x": [np.float64(1.5), np.float64(math.nan)], "n": np.int64(3).item()})
@example("é")
@example(math.nan)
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


@given(_values)
@example({**_POSE, "reproj_rms_px": math.nan})
def test_an_encoded_record_sends_the_bytes_of_its_record(value: Any) -> None:
    record = {"type": "pose", "value": value}
    encoded = EncodedRecord(record)
    assert encoded == record and encoded.json == _walked(record)
    assert encode_event(encoded) is encoded.json


def test_an_encoded_record_is_read_only() -> None:
    encoded = EncodedRecord({"type": "pose", "t": 1.0})
    changes: list[tuple[str, tuple[Any, ...]]] = [
        ("__setitem__", ("t", 2.0)),
        ("__delitem__", ("t",)),
        ("__ior__", ({"t": 2.0},)),
        ("update", ({"t": 2.0},)),
        ("pop", ("t",)),
        ("setdefault", ("x", 1)),
        ("popitem", ()),
        ("clear", ()),
    ]
    for name, args in changes:
        with pytest.raises(TypeError, match="read-only"):
            getattr(encoded, name)(*args)
    assert encoded == {"type": "pose", "t": 1.0}
    assert encode_event(encoded) == b'{"type":"pose","t":1.0}'


def test_the_store_returns_the_json_it_stored_and_serves(tmp_path: Path) -> None:
    store = Store(tmp_path / "g.sqlite3", wall_clock=lambda: 1_800_000_000.0)
    pose = {**_POSE, "reproj_rms_px": math.nan, "index": 4}
    data = store.add_pose(pose)
    group = {"type": "group", "robot": 1, "t": 2.0, "views": [{"node": 1, "sigma": math.inf}]}
    group_data = store.add_group(group)
    assert data == _walked(pose) and group_data == _walked(group)  # stamped in place
    assert pose["run"] == store.run and pose["t_wall"] == 1_800_000_002.000627
    assert [b.encode("utf-8") for b in store.pose_page(1).bodies] == [data]  # pending
    assert store.flush(wait=10.0)
    assert [b.encode("utf-8") for b in store.pose_page(1).bodies] == [data]  # on disk
    assert [encode_event(g) for g in store.groups()] == [group_data]
    store.close()


def _old_matrix(m: Any) -> Any:
    """The covariance as `pose_record` wrote it before it was unrolled."""
    if not all(math.isfinite(c) for row in m for c in row):
        return None
    return [[round(c, 12) for c in row] for row in m]


_any_float = st.floats(allow_nan=True, allow_infinity=True)
_vec = st.tuples(_any_float, _any_float, _any_float)


@given(st.tuples(_vec, _vec, _vec))
@example(((1e308, 1e308, 0.0), (0.0,) * 3, (0.0,) * 3))  # finite, but the sum overflows
@example(((math.inf, -math.inf, 0.0), (0.0,) * 3, (0.0,) * 3))
@example(((7.5275418e-05, -1.1584168e-05, -1.0e-05),) * 3)
def test_the_covariance_is_written_as_before(m: Any) -> None:
    got, want = _matrix(m), _old_matrix(m)
    assert json.dumps(got) == json.dumps(want)
