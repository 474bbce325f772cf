"""MEAS.json parsing: good input becomes arrays, bad input names the field."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gateway.calibration.nodemap import MeasurementsError, load_measurements, parse_measurements


def _meas() -> dict[str, object]:
    return {
        "nodes": [3, 1, 2],
        "ranges": [[1, 2, 1.0], [2, 1, 1.2], [2, 3, 2.0]],
        "vision": [{"node": 1, "seen": [[1.1, 0.5]]}],
        "compass": {"2": 0.25},
        "anchors": {"3": [4.0, 5.0]},
    }


def test_parses_and_averages_duplicate_ranges() -> None:
    m = parse_measurements(_meas())
    assert m.ids.tolist() == [1, 2, 3]
    assert m.edges.tolist() == [[0, 1], [1, 2]]
    assert m.dist.tolist() == [1.1, 2.0]
    assert m.vision[0].tolist() == [[1.1, 0.5]]
    assert m.vision[2].shape == (0, 2)
    assert m.compass[1] == 0.25 and np.isnan(m.compass[0])
    assert m.anchors[2].tolist() == [4.0, 5.0] and np.isnan(m.anchors[0]).all()


@pytest.mark.parametrize(
    ("path", "value", "field", "words"),
    [
        (("ranges", 1, 2), -1.0, "ranges[1][2]", "positive"),
        (("ranges", 0, 0), 9, "ranges[0][0]", "not in nodes"),
        (("ranges", 2, 1), "x", "ranges[2][1]", "integer node id"),
        (("vision", 0, "seen", 0, 1), None, "vision[0].seen[0][1]", "bearing"),
        (("vision", 0, "node"), 7, "vision[0].node", "not in nodes"),
        (("anchors", "3"), [1.0], 'anchors."3"', "2 items"),
        (("compass", "2"), True, 'compass."2"', "heading"),
    ],
)
def test_errors_name_the_field(
    path: tuple[object, ...], value: object, field: str, words: str
) -> None:
    data = _meas()
    target: object = data
    for key in path[:-1]:
        target = target[key]  # type: ignore[index]
    target[path[-1]] = value  # type: ignore[index]
    with pytest.raises(MeasurementsError) as exc:
        parse_measurements(data)
    assert exc.value.field == field
    assert str(exc.value).startswith(field + ": ")
    assert words in str(exc.value)


def test_missing_and_unknown_fields() -> None:
    with pytest.raises(MeasurementsError, match=r"^ranges: missing required field$"):
        parse_measurements({"nodes": [1]})
    with pytest.raises(MeasurementsError, match=r"^extra: unknown field$"):
        parse_measurements({"nodes": [1], "ranges": [], "extra": 1})
    with pytest.raises(MeasurementsError, match=r"^nodes\[1\]: node 1 is listed twice$"):
        parse_measurements({"nodes": [1, 1], "ranges": []})


def test_self_range_is_an_error() -> None:
    with pytest.raises(MeasurementsError, match=r"^ranges\[0\]\[1\]: range from node 1 to itself$"):
        parse_measurements({"nodes": [1], "ranges": [[1, 1, 2.0]]})


def test_json_syntax_error_gives_line_and_column(tmp_path: Path) -> None:
    f = tmp_path / "MEAS.json"
    f.write_text('{"nodes": [1],\n "ranges": [}\n')
    with pytest.raises(MeasurementsError, match=r"^\$: not valid JSON at line 2 column 13"):
        load_measurements(f)
    f.write_text(json.dumps(_meas()))
    assert load_measurements(f).n == 3
