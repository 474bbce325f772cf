"""The report path builds its per-key-frame views and per-group ViewGroups with
`protocol.messages.unchecked` (fields set through the slots, no dataclass __init__). That is
the same object only while the classes check nothing when built; this says so, and that the
views and groups of a replay equal (==, hash) ones made by the classes' own constructors."""

from __future__ import annotations

import dataclasses

from gateway.core.events import GroupClosed, View, ViewGroup
from gateway.core.pipeline import Pipeline, PipelineConfig

from .traffic import feed, make_traffic


def _rebuilt(obj: object) -> object:
    cls = type(obj)
    return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(cls)})  # type: ignore[arg-type]


def test_views_and_groups_check_nothing_when_built() -> None:
    for cls in (View, ViewGroup):
        assert not hasattr(cls, "__post_init__")
        params = dataclasses.fields(cls)
        assert all(f.init and f.default is dataclasses.MISSING for f in params)


def test_replayed_views_and_groups_equal_the_constructors() -> None:
    events = feed(
        Pipeline(PipelineConfig.for_mode("fine", generate_beacons=False)),
        make_traffic(duration_s=30.0, loss=0.2, dup=0.05, seed=5),
    )
    groups = [e.group for e in events if isinstance(e, GroupClosed)]
    assert len(groups) > 20
    for g in groups:
        again = _rebuilt(g)
        assert again == g and hash(again) == hash(g)
        for v in g.views:
            assert _rebuilt(v) == v and hash(_rebuilt(v)) == hash(v)
