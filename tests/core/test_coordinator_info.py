"""CoordinatorInfo: the gateway's queries to its own radio and what it makes of the answers."""

from __future__ import annotations

from gateway.core.coordinator import QUERIED, CoordinatorInfo
from gateway.core.events import CoordinatorChecked
from gateway.core.pipeline import Pipeline, PipelineConfig
from protocol.xbee import AtCommand, AtCommandResponse, AtStatus


def _answers(queries: list[AtCommand], values: dict[bytes, bytes]) -> list[AtCommandResponse]:
    return [
        AtCommandResponse(q.frame_id, q.command, AtStatus.OK, values.get(q.command, b"\x00"))
        for q in queries
    ]


VALUES = {
    b"AP": b"\x02",
    b"BD": b"\x07",
    b"SH": bytes.fromhex("0013A200"),
    b"SL": bytes.fromhex("40B0C0DE"),
    b"ID": bytes.fromhex("0000000000001234"),
    b"CH": b"\x0f",
    b"VR": bytes.fromhex("4061"),
}


def test_a_round_of_answers_fills_the_state_without_warnings() -> None:
    info = CoordinatorInfo(api_mode=2, baud=115200)
    queries = info.queries(1.0)
    assert [q.command for q in queries] == list(QUERIED)
    assert len({q.frame_id for q in queries}) == len(queries)
    assert all(info.on_response(a) for a in _answers(queries, VALUES))
    st = info.state()
    assert st["address64"] == "0013A20040B0C0DE" and st["baud"] == 115200
    assert (st["pan_id"], st["channel"], st["firmware"]) == ("0000000000001234", 15, "4061")
    assert st["warnings"] == []


def test_answers_that_are_not_ours_are_left_alone() -> None:
    info = CoordinatorInfo(api_mode=2, baud=115200)
    info.queries(0.0)
    assert not info.on_response(AtCommandResponse(1, b"AP", AtStatus.OK, b"\x01"))  # another id
    assert not info.on_response(AtCommandResponse(0xF0, b"NI", AtStatus.OK, b"x"))  # other command
    assert info.values == {}


def test_mismatches_and_failed_queries_become_one_sentence_each() -> None:
    info = CoordinatorInfo(api_mode=2, baud=115200)
    queries = info.queries(0.0)
    values = {**VALUES, b"AP": b"\x01", b"BD": b"\x03", b"MY": b"\x12\x34"}
    for a in _answers(queries, values):
        if a.command == b"HV":
            a = AtCommandResponse(a.frame_id, a.command, AtStatus.INVALID_COMMAND)
        info.on_response(a)
    w = info.warnings
    assert any("AP=1 but the gateway is configured for AP=2" in s for s in w)
    assert any("BD=3 (9600 baud)" in s for s in w)
    assert any("0x1234, not 0x0000" in s for s in w)
    assert "ATHV query failed: INVALID_COMMAND" in w


def test_the_pipeline_asks_at_start_and_reports_once_every_answer_is_in() -> None:
    p = Pipeline(PipelineConfig.for_mode("fine"))
    sends = p.start(2.0)
    queries = [ev.frame for ev in sends]  # type: ignore[union-attr]
    assert all(isinstance(q, AtCommand) for q in queries)
    events = []
    for a in _answers(queries, VALUES):  # type: ignore[arg-type]
        events += p.feed_received(2.1, a)
    (checked,) = events
    assert isinstance(checked, CoordinatorChecked) and checked.warnings == ()
    assert checked.state["address64"] == "0013A20040B0C0DE"
