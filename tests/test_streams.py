"""service.streams: which frames and maps the service takes, scene by scene."""

from __future__ import annotations

import numpy as np
import pytest

from replay.maps import RoadMap, Route
from service.streams import Refused, StreamBook, StreamConfig


def _map(shift_m: float = 0.0) -> RoadMap:
    line = np.array([[0.0, 0.0], [50.0, 0.0]]) + shift_m
    route = Route("a->b", "a", "b", line, np.array([10.0, 10.0]))
    return RoadMap("m", (), {route.route_id: route})


def _refused(book: StreamBook, *args: object) -> str:
    with pytest.raises(Refused) as refused:
        book.admit(*args)  # type: ignore[arg-type]
    return refused.value.reason


def test_frames_rise_within_an_epoch_and_gaps_are_counted_missing() -> None:
    book = StreamBook()
    assert book.admit("s", 7, 10, 0.0).restarted
    assert book.admit("s", 7, 11, 0.1).missing == 0
    assert book.admit("s", 7, 14, 0.2).missing == 2
    assert _refused(book, "s", 7, 14, 0.3) == "duplicate_frame"
    assert _refused(book, "s", 7, 12, 0.3) == "out_of_order"
    assert book.frames_missing == 2 and book.scenes["s"].frames_missing == 2


def test_a_new_epoch_restarts_the_scene_whatever_its_frame_ids() -> None:
    book = StreamBook()
    book.admit("s", 1, 500, 0.0)
    book.offer_map("s", 1, _map())
    again = book.admit("s", 2, 3, 1.0)  # a restarted publisher: lower frame ids
    assert again.restarted and book.scenes["s"].last_frame == 3
    assert book.scenes["s"].has_map and book.wants_map("s") == 2  # old map until the new
    assert book.admit("s", 2, 4, 1.1).missing == 0


def test_one_frame_far_ahead_cannot_lock_the_scene_out() -> None:
    book = StreamBook(StreamConfig(max_frame_jump=100))
    book.admit("s", 1, 10, 0.0)
    assert _refused(book, "s", 1, 2**62, 0.1) == "frame_jump"
    assert not book.admit("s", 1, 11, 0.2).restarted  # the real stream goes on
    assert book.scenes["s"].last_frame == 11


def test_a_real_jump_is_taken_at_its_second_frame() -> None:
    book = StreamBook(StreamConfig(max_frame_jump=100))
    book.admit("s", 1, 10, 0.0)
    assert _refused(book, "s", 1, 5000, 0.1) == "frame_jump"
    book.admit("s", 1, 5001, 0.2)
    assert book.scenes["s"].last_frame == 5001 and book.frames_missing == 0


def test_scenes_are_bounded_and_idle_ones_close() -> None:
    book = StreamBook(StreamConfig(max_scenes=2, scene_idle_s=5.0))
    book.admit("a", 1, 0, 0.0)
    book.admit("b", 1, 0, 3.0)
    assert _refused(book, "c", 1, 0, 4.0) == "too_many_scenes"
    assert book.close_idle(6.0) == ["a"]
    assert book.admit("c", 1, 0, 6.0).restarted and set(book.scenes) == {"b", "c"}


def test_maps_only_for_a_streamed_scene_with_its_epoch_and_never_replaced_within_it() -> None:
    book = StreamBook()
    with pytest.raises(Refused, match="maps_unsolicited"):
        book.offer_map("made-up", 1, _map())
    assert "made-up" not in book.scenes
    book.admit("s", 4, 0, 0.0)
    with pytest.raises(Refused, match="maps_unsolicited"):
        book.offer_map("s", 5, _map())  # another epoch's
    assert book.offer_map("s", 4, _map()) and book.wants_map("s") is None
    assert not book.offer_map("s", 4, _map())  # the same map again
    with pytest.raises(Refused, match="map_replaced"):
        book.offer_map("s", 4, _map(shift_m=1000.0))
    assert book.scenes["s"].road_map is not None
    assert book.scenes["s"].road_map.to_json() == _map().to_json()
