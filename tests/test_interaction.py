"""INTERACTION track files: every variant read, every fault named, round trips exact."""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from replay.interaction import (
    TrackFileError,
    columns_of,
    format_recording,
    inspect_file,
    iter_csv_chunks,
    read_recording,
    read_recording_with_warnings,
    write_recording,
)
from replay.types import AgentKey, AgentType, Recording, Track, TrackFormat


def lines(*rows: str) -> str:
    return "\n".join(rows) + "\n"


V = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
P = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"

# Canonical files, exactly as write_recording formats them.
VEHICLE = lines(
    V,
    "1,1,100,car,1018.160,958.990,1.610,-6.170,-1.316,4.92,2.03",
    "1,2,200,car,1018.321,958.373,1.605,-6.168,-1.315,4.92,2.03",
    "2,2,200,truck,1000.000,950.000,0.000,-0.000,3.142,12.00,2.50",
    "2,3,300,truck,1000.000,950.000,0.000,0.000,3.142,12.00,2.50",
)
PEDESTRIAN = lines(
    P,
    "1,5,500,pedestrian/bicycle,990.500,1001.250,0.500,1.000",
    "1,6,600,pedestrian/bicycle,990.550,1001.350,0.500,1.000",
    "3,6,600,pedestrian/bicycle,980.000,1000.000,-1.200,0.000",
)
CHALLENGE_VEHICLE = lines(
    "case_id," + V,
    "1,1,1,100,car,10.000,20.000,1.000,0.000,0.000,4.50,1.80",
    "1,1,2,200,car,10.100,20.000,1.000,0.000,0.000,4.50,1.80",
    "1,2,1,100,car,30.000,20.000,-1.000,0.000,3.142,4.60,1.90",
    "2,1,1,100,car,50.000,60.000,0.000,2.000,1.571,5.00,2.00",
)
CHALLENGE_PEDESTRIAN = lines(
    "case_id," + P,
    "7,1,1,100,pedestrian/bicycle,1.000,2.000,0.300,0.400",
    "7,1,2,200,pedestrian/bicycle,1.030,2.040,0.300,0.400",
    "8,1,1,100,pedestrian/bicycle,5.000,6.000,0.000,0.000",
)
CANONICAL = {
    "vehicle": VEHICLE,
    "pedestrian": PEDESTRIAN,
    "challenge_vehicle": CHALLENGE_VEHICLE,
    "challenge_pedestrian": CHALLENGE_PEDESTRIAN,
}

# Real pedestrian/bicycle files write `P<n>` track ids; rows sort by (case,) prefix, number.
PEDESTRIAN_PREFIXED = lines(
    P,
    "P1,5,500,pedestrian/bicycle,990.500,1001.250,0.500,1.000",
    "P1,6,600,pedestrian/bicycle,990.550,1001.350,0.500,1.000",
    "P12,6,600,pedestrian/bicycle,980.000,1000.000,-1.200,0.000",
)
PEDESTRIAN_PREFIXED_KEYS = [AgentKey(None, 1, "P"), AgentKey(None, 12, "P")]
CHALLENGE_PEDESTRIAN_PREFIXED = lines(
    "case_id," + P,
    "7,P1,1,100,pedestrian/bicycle,1.000,2.000,0.300,0.400",
    "7,P1,2,200,pedestrian/bicycle,1.030,2.040,0.300,0.400",
    "8,P1,1,100,pedestrian/bicycle,5.000,6.000,0.000,0.000",
)
CHALLENGE_PEDESTRIAN_PREFIXED_KEYS = [AgentKey(7, 1, "P"), AgentKey(8, 1, "P")]
# Plain and prefixed ids side by side are different tracks: "" < "B" < "P".
PEDESTRIAN_MIXED_PREFIXES = lines(
    P,
    "1,1,100,pedestrian/bicycle,0.000,0.000,0.000,0.000",
    "2,1,100,pedestrian/bicycle,1.000,0.000,0.000,0.000",
    "B1,1,100,bicycle,2.000,0.000,0.000,0.000",
    "P1,1,100,pedestrian,3.000,0.000,0.000,0.000",
    "P2,1,100,pedestrian,4.000,0.000,0.000,0.000",
)
PEDESTRIAN_MIXED_PREFIXES_KEYS = [
    AgentKey(None, 1),
    AgentKey(None, 2),
    AgentKey(None, 1, "B"),
    AgentKey(None, 1, "P"),
    AgentKey(None, 2, "P"),
]
# Prediction-challenge vehicle files carry pedestrian/bicycle rows with empty
# psi_rad, length and width: those tracks have no heading and no box.
CHALLENGE_VEHICLE_BOXLESS = lines(
    "case_id," + V,
    "1,1,1,100,car,10.000,20.000,1.000,0.000,0.000,4.50,1.80",
    "1,1,2,200,car,10.100,20.000,1.000,0.000,0.000,4.50,1.80",
    "1,3,1,100,bicycle,15.000,22.000,3.000,0.000,,,",
    "1,P2,1,100,pedestrian/bicycle,12.000,25.000,0.500,0.000,,,",
    "1,P2,2,200,pedestrian/bicycle,12.050,25.000,0.500,0.000,,,",
    "2,P2,1,100,pedestrian/bicycle,50.000,60.000,0.000,1.000,,,",
)
CHALLENGE_VEHICLE_BOXLESS_KEYS = [
    AgentKey(1, 1),
    AgentKey(1, 3),
    AgentKey(1, 2, "P"),
    AgentKey(2, 2, "P"),
]
VEHICLE_BOXLESS = lines(
    V,
    "1,1,100,car,1018.160,958.990,1.610,-6.170,-1.316,4.92,2.03",
    "2,1,100,bicycle,1000.000,950.000,2.000,0.000,,,",
    "2,2,200,bicycle,1000.200,950.000,2.000,0.000,,,",
)
ROUND_TRIP = {
    **CANONICAL,
    "pedestrian-prefixed-ids": PEDESTRIAN_PREFIXED,
    "challenge-pedestrian-prefixed-ids": CHALLENGE_PEDESTRIAN_PREFIXED,
    "pedestrian-mixed-prefixes": PEDESTRIAN_MIXED_PREFIXES,
    "challenge-vehicle-boxless-pedestrians": CHALLENGE_VEHICLE_BOXLESS,
    "vehicle-boxless-bicycle": VEHICLE_BOXLESS,
}

# Variants that must read as the same recording as a canonical file.
VEHICLE_EXTRA_COLUMNS = lines(
    V + ",acc_long,acc_lat",
    "1,1,100,car,1018.160,958.990,1.610,-6.170,-1.316,4.92,2.03,0.1,nan",
    "1,2,200,car,1018.321,958.373,1.605,-6.168,-1.315,4.92,2.03,0.1,",
    "2,2,200,truck,1000.000,950.000,0.000,-0.000,3.142,12.00,2.50,x,0",
    "2,3,300,truck,1000.000,950.000,0.000,0.000,3.142,12.00,2.50,0,0",
)
VEHICLE_REORDERED = lines(
    "x,y,frame_id,track_id,width,length,psi_rad,vy,vx,agent_type,timestamp_ms",
    "1000.000,950.000,3,2,2.50,12.00,3.142,0.000,0.000,truck,300",
    "1018.160,958.990,1,1,2.03,4.92,-1.316,-6.170,1.610,car,100",
    "1000.000,950.000,2,2,2.50,12.00,3.142,-0.000,0.000,truck,200",
    "1018.321,958.373,2,1,2.03,4.92,-1.315,-6.168,1.605,car,200",
)
VEHICLE_BOM_CRLF_SPACES = (
    "\ufeff"
    + " Track_ID , frame_id ,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\r\n"
    + " 1 , 1 ,100, car ,1018.16 ,958.99,1.61,-6.17,-1.316,4.92,2.03\r\n"
    + "1,2,200,car,1018.321,958.373,1.605,-6.168,-1.315,4.92,2.03\r\n"
    + "2,2,200,truck,1000,950,0,-0,3.142,12,2.5\r\n"
    + "2,3,300,truck,1000,950,0,0,3.142,12,2.5\r\n"
    + "\r\n  \r\n\r\n"
)
VEHICLE_FLOAT_IDS_UNSORTED = lines(
    V,
    "2.0,3.0,300.0,truck,1000.000,950.000,0.000,0.000,3.142,12.00,2.50",
    "1.0,2.0,200.0,car,1018.321,958.373,1.605,-6.168,-1.315,4.92,2.03",
    "2.0,2.0,200.0,truck,1000.000,950.000,0.000,-0.000,3.142,12.00,2.50",
    "1.0,1.0,100.0,car,1018.160,958.990,1.610,-6.170,-1.316,4.92,2.03",
)
CHALLENGE_VEHICLE_FLOAT_IDS = lines(  # as the prediction-challenge files write them
    "case_id," + V,
    "1.0,1.0,1.0,100,car,10.000,20.000,1.000,0.000,0.000,4.50,1.80",
    "1.0,1.0,2.0,200,car,10.100,20.000,1.000,0.000,0.000,4.50,1.80",
    "1.0,2.0,1.0,100,car,30.000,20.000,-1.000,0.000,3.142,4.60,1.90",
    "2.0,1.0,1.0,100,car,50.000,60.000,0.000,2.000,1.571,5.00,2.00",
)
CHALLENGE_PEDESTRIAN_CASES_OFFSET = lines(  # timestamps offset per case, 1 ms jitter
    "case_id," + P,
    "7,1,1,100,pedestrian/bicycle,1.000,2.000,0.300,0.400",
    "7,1,2,201,pedestrian/bicycle,1.030,2.040,0.300,0.400",
    "8,1,1,90100,pedestrian/bicycle,5.000,6.000,0.000,0.000",
)

PEDESTRIAN_PREFIXED_SPACES_FLOATS_UNSORTED = lines(  # float frame ids, padded track ids
    P,
    " P12 ,6.0,600,pedestrian/bicycle,980.000,1000.000,-1.200,0.000",
    "P1,6.0,600,pedestrian/bicycle,990.550,1001.350,0.500,1.000",
    "P01,5.0,500,pedestrian/bicycle,990.500,1001.250,0.500,1.000",
)
CHALLENGE_VEHICLE_BOXLESS_BLANKS_REORDERED = lines(  # whitespace-only box fields are empty too
    "width,length,psi_rad," + "case_id," + V.removesuffix(",psi_rad,length,width"),
    " , , ,2,P2,1,100,pedestrian/bicycle,50.000,60.000,0.000,1.000",
    ",,,1,P2,2,200,pedestrian/bicycle,12.050,25.000,0.500,0.000",
    "1.80,4.50,0.000,1,1,1,100,car,10.000,20.000,1.000,0.000",
    ",,,1,3.0,1,100,bicycle,15.000,22.000,3.000,0.000",
    ",,,1,P2,1,100,pedestrian/bicycle,12.000,25.000,0.500,0.000",
    "1.80,4.50,0.000,1,1,2,200,car,10.100,20.000,1.000,0.000",
)

SAME_AS_CANONICAL = {
    "extra-columns": (VEHICLE_EXTRA_COLUMNS, "vehicle", ("acc_long", "acc_lat")),
    "prefixed-ids-spaces-leading-zero-unsorted": (
        PEDESTRIAN_PREFIXED_SPACES_FLOATS_UNSORTED,
        "pedestrian-prefixed-ids",
        (),
    ),
    "boxless-blank-fields-reordered-columns": (
        CHALLENGE_VEHICLE_BOXLESS_BLANKS_REORDERED,
        "challenge-vehicle-boxless-pedestrians",
        (),
    ),
    "reordered-columns": (VEHICLE_REORDERED, "vehicle", ()),
    "bom-crlf-spaces-upper-case": (VEHICLE_BOM_CRLF_SPACES, "vehicle", ()),
    "float-ids-unsorted-rows": (VEHICLE_FLOAT_IDS_UNSORTED, "vehicle", ()),
    "challenge-float-ids": (CHALLENGE_VEHICLE_FLOAT_IDS, "challenge_vehicle", ()),
}

VEHICLE_NO_AGENT_TYPE = lines(
    "track_id,frame_id,timestamp_ms,x,y,vx,vy,psi_rad,length,width",
    "1,1,100,1018.160,958.990,1.610,-6.170,-1.316,4.92,2.03",
    "4,1,100,1000.000,950.000,0.000,0.000,3.142,12.00,2.50",
)
PEDESTRIAN_NO_AGENT_TYPE = lines(
    "track_id,frame_id,timestamp_ms,x,y,vx,vy",
    "1,1,100,1.000,2.000,0.300,0.400",
)
CHALLENGE_PEDESTRIAN_NO_AGENT_TYPE = lines(
    "case_id,track_id,frame_id,timestamp_ms,x,y,vx,vy",
    "3,1,1,100,1.000,2.000,0.300,0.400",
)


def read_recording_from_text(text: str) -> Recording:
    with tempfile.TemporaryDirectory() as folder:
        return read_recording(write(Path(folder), text))


def write(tmp_path: Path, text: str | bytes, name: str = "tracks.csv") -> Path:
    path = tmp_path / name
    if isinstance(text, str):
        path.write_bytes(text.encode("utf-8"))
    else:
        path.write_bytes(text)
    return path


# ---------------------------------------------------------------------------- variants


def test_vehicle_file_values_land_in_the_right_fields(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path, VEHICLE))
    assert rec.format is TrackFormat.VEHICLE
    assert [t.key for t in rec.tracks] == [AgentKey(None, 1), AgentKey(None, 2)]
    car, truck = rec.tracks
    assert car.agent_type is AgentType.CAR and truck.agent_type is AgentType.TRUCK
    np.testing.assert_array_equal(car.frame_ids, [1, 2])
    np.testing.assert_array_equal(car.timestamp_ms, [100, 200])
    np.testing.assert_array_equal(car.xy_m, [[1018.160, 958.990], [1018.321, 958.373]])
    np.testing.assert_array_equal(car.velocity_mps, [[1.610, -6.170], [1.605, -6.168]])
    assert car.heading_rad is not None
    np.testing.assert_array_equal(car.heading_rad, [-1.316, -1.315])
    assert (car.length_m, car.width_m) == (4.92, 2.03)
    assert (truck.length_m, truck.width_m) == (12.0, 2.5)
    assert rec.extra_columns == () and not rec.defaulted_agent_type


def test_pedestrian_file_has_no_heading_or_box(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path, PEDESTRIAN))
    assert rec.format is TrackFormat.PEDESTRIAN
    assert [(t.key.track_id, len(t)) for t in rec.tracks] == [(1, 2), (3, 1)]
    assert all(t.heading_rad is None and t.length_m is None for t in rec.tracks)
    assert {t.agent_type for t in rec.tracks} == {AgentType.PEDESTRIAN_BICYCLE}
    np.testing.assert_array_equal(rec.tracks[0].xy_m[1], [990.55, 1001.35])


@pytest.mark.parametrize(
    ("text", "fmt", "keys"),
    [
        (
            CHALLENGE_VEHICLE,
            TrackFormat.CHALLENGE_VEHICLE,
            [AgentKey(1, 1), AgentKey(1, 2), AgentKey(2, 1)],
        ),
        (CHALLENGE_PEDESTRIAN, TrackFormat.CHALLENGE_PEDESTRIAN, [AgentKey(7, 1), AgentKey(8, 1)]),
    ],
    ids=["challenge-vehicle", "challenge-pedestrian"],
)
def test_challenge_track_ids_are_per_case(
    tmp_path: Path, text: str, fmt: TrackFormat, keys: list[AgentKey]
) -> None:
    rec = read_recording(write(tmp_path, text))
    assert rec.format is fmt
    assert [t.key for t in rec.tracks] == keys
    assert rec.case_ids == tuple(dict.fromkeys(k.case_id for k in keys))


@pytest.mark.parametrize(
    ("text", "keys", "names"),
    [
        (PEDESTRIAN_PREFIXED, PEDESTRIAN_PREFIXED_KEYS, ["P1", "P12"]),
        (CHALLENGE_PEDESTRIAN_PREFIXED, CHALLENGE_PEDESTRIAN_PREFIXED_KEYS, ["7:P1", "8:P1"]),
        (
            PEDESTRIAN_MIXED_PREFIXES,
            PEDESTRIAN_MIXED_PREFIXES_KEYS,
            ["1", "2", "B1", "P1", "P2"],
        ),
        (
            CHALLENGE_VEHICLE_BOXLESS,
            CHALLENGE_VEHICLE_BOXLESS_KEYS,
            ["1:1", "1:3", "1:P2", "2:P2"],
        ),
    ],
    ids=["pedestrian", "challenge-pedestrian", "mixed-prefixes", "challenge-vehicle"],
)
def test_prefixed_track_ids_are_kept_in_the_key(
    tmp_path: Path, text: str, keys: list[AgentKey], names: list[str]
) -> None:
    rec, warnings = read_recording_with_warnings(write(tmp_path, text))
    assert [t.key for t in rec.tracks] == keys == sorted(keys)
    assert [str(t.key) for t in rec.tracks] == names
    assert warnings == ()


def test_mixed_prefix_tracks_keep_their_own_rows(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path, PEDESTRIAN_MIXED_PREFIXES))
    assert [float(t.xy_m[0, 0]) for t in rec.tracks] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert [t.agent_type for t in rec.tracks][2:4] == [AgentType.BICYCLE, AgentType.PEDESTRIAN]


@pytest.mark.parametrize(
    ("text", "boxless"),
    [
        (CHALLENGE_VEHICLE_BOXLESS, [False, True, True, True]),
        (VEHICLE_BOXLESS, [False, True]),
    ],
    ids=["challenge-vehicle", "vehicle"],
)
def test_empty_box_fields_give_a_track_without_heading_or_box(
    tmp_path: Path, text: str, boxless: list[bool]
) -> None:
    rec, warnings = read_recording_with_warnings(write(tmp_path, text))
    assert rec.format.has_box
    assert [t.heading_rad is None for t in rec.tracks] == boxless
    assert [t.length_m is None and t.width_m is None for t in rec.tracks] == boxless
    for t in rec.tracks:
        if t.length_m is not None:
            assert t.heading_rad is not None and np.isfinite(t.heading_rad).all()
        else:
            assert not t.agent_type.is_vehicle
            # no heading recorded: the velocity direction stands in
            np.testing.assert_array_equal(
                t.yaw_rad, np.arctan2(t.velocity_mps[:, 1], t.velocity_mps[:, 0])
            )
    assert warnings == ()  # NaN placeholders are no "box change"


def test_empty_box_on_an_unknown_agent_type_is_accepted(tmp_path: Path) -> None:
    text = lines(V, "1,1,100,scooter,0.000,0.000,1.000,0.000,,,")
    rec, warnings = read_recording_with_warnings(write(tmp_path, text))
    assert rec.tracks[0].agent_type is AgentType.OTHER and rec.tracks[0].length_m is None
    assert len(warnings) == 1 and "'scooter'" in warnings[0]
    assert format_recording(rec) == lines(V, "1,1,100,other,0.000,0.000,1.000,0.000,,,")


@pytest.mark.parametrize(
    ("text", "canonical", "extra"),
    list(SAME_AS_CANONICAL.values()),
    ids=list(SAME_AS_CANONICAL),
)
def test_variant_reads_as_the_canonical_recording(
    tmp_path: Path, text: str, canonical: str, extra: tuple[str, ...]
) -> None:
    want = read_recording(write(tmp_path, ROUND_TRIP[canonical], "canonical.csv"))
    got = read_recording(write(tmp_path, text))
    assert got == want
    assert got.extra_columns == extra
    assert format_recording(got) == ROUND_TRIP[canonical]


@pytest.mark.parametrize(
    ("text", "fmt", "agent_type"),
    [
        (VEHICLE_NO_AGENT_TYPE, TrackFormat.VEHICLE, AgentType.CAR),
        (PEDESTRIAN_NO_AGENT_TYPE, TrackFormat.PEDESTRIAN, AgentType.PEDESTRIAN_BICYCLE),
        (
            CHALLENGE_PEDESTRIAN_NO_AGENT_TYPE,
            TrackFormat.CHALLENGE_PEDESTRIAN,
            AgentType.PEDESTRIAN_BICYCLE,
        ),
    ],
    ids=["vehicle", "pedestrian", "challenge-pedestrian"],
)
def test_missing_agent_type_defaults_per_format(
    tmp_path: Path, text: str, fmt: TrackFormat, agent_type: AgentType
) -> None:
    rec, warnings = read_recording_with_warnings(write(tmp_path, text))
    assert rec.format is fmt and rec.defaulted_agent_type
    assert {t.agent_type for t in rec.tracks} == {agent_type}
    assert any("no agent_type column" in w for w in warnings)
    # Written back, the column is there and holds the default.
    assert f",{agent_type.value}," in format_recording(rec).splitlines()[1]


def test_timestamp_offset_is_per_case_with_1ms_tolerance(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path, CHALLENGE_PEDESTRIAN_CASES_OFFSET))
    np.testing.assert_array_equal(rec.tracks[0].timestamp_ms, [100, 201])
    np.testing.assert_array_equal(rec.tracks[1].timestamp_ms, [90100])


UNKNOWN_TYPES = lines(
    P,
    "1,1,100,bus,0,0,0,0",
    "1,2,200, BUS ,0,0,0,0",
    "2,1,100,Pedestrian/Bicycle,0,0,0,0",
    "3,1,100,wheelchair,0,0,0,0",
)


def test_unknown_agent_types_are_other_counted_in_warnings(tmp_path: Path) -> None:
    rec, warnings = read_recording_with_warnings(write(tmp_path, UNKNOWN_TYPES))
    assert [t.agent_type for t in rec.tracks] == [
        AgentType.OTHER,
        AgentType.PEDESTRIAN_BICYCLE,
        AgentType.OTHER,
    ]
    assert sorted(warnings) == [
        "1 rows (1 tracks) have agent_type 'wheelchair', not an INTERACTION type: read as 'other'",
        "2 rows (1 tracks) have agent_type 'bus', not an INTERACTION type: read as 'other'",
    ]


BOX_AND_TYPE_CHANGE = lines(  # rows out of order: "first" means first frame, not first line
    V,
    "1,2,200,truck,0,0,0,0,0,5.00,2.10",
    "1,1,100,car,0,0,0,0,0,4.00,2.00",
    "2,1,100,car,0,0,0,0,0,4.00,2.00",
    "2,2,200,car,0,0,0,0,0,4.00,2.00",
)


def test_box_and_type_changes_keep_the_first_frame_with_a_warning(tmp_path: Path) -> None:
    rec, warnings = read_recording_with_warnings(write(tmp_path, BOX_AND_TYPE_CHANGE))
    first = rec.tracks[0]
    assert (first.agent_type, first.length_m, first.width_m) == (AgentType.CAR, 4.0, 2.0)
    assert len(warnings) == 2
    assert "1 tracks change agent_type" in warnings[0] and "line 3" in warnings[0]
    assert "1 tracks change length/width" in warnings[1]


def test_read_arrays_are_read_only(tmp_path: Path) -> None:
    track = read_recording(write(tmp_path, VEHICLE)).tracks[0]
    with pytest.raises(ValueError, match="read-only"):
        track.xy_m[0, 0] = 0.0


# ---------------------------------------------------------------------------- types


@pytest.mark.parametrize(
    ("key", "text"),
    [
        (AgentKey(None, 12), "12"),
        (AgentKey(None, 12, "P"), "P12"),
        (AgentKey(3, 12, "P"), "3:P12"),
        (AgentKey(3, 12), "3:12"),
        (AgentKey(0, 0, "Ped"), "0:Ped0"),
    ],
    ids=["plain", "prefixed", "case-prefixed", "case", "long-prefix"],
)
def test_agent_key_str_is_the_id_as_written(key: AgentKey, text: str) -> None:
    assert str(key) == text


def test_agent_key_keeps_its_positional_fields() -> None:
    key = AgentKey(3, 12)
    assert (key.case_id, key.track_id, key.prefix) == (3, 12, "")
    assert key == AgentKey(3, 12, "") != AgentKey(3, 12, "P")
    assert len({AgentKey(3, 12), AgentKey(3, 12, ""), AgentKey(3, 12, "P")}) == 2


UNSORTED_KEYS = [
    AgentKey(2, 1),
    AgentKey(1, 5, "P"),
    AgentKey(None, 9),
    AgentKey(1, 10),
    AgentKey(1, 2, "P"),
    AgentKey(1, 3, "B"),
    AgentKey(None, 1, "P"),
    AgentKey(0, 7),
]
SORTED_KEYS = [  # case (None first), then prefix ("" first), then number (not text)
    AgentKey(None, 9),
    AgentKey(None, 1, "P"),
    AgentKey(0, 7),
    AgentKey(1, 10),
    AgentKey(1, 3, "B"),
    AgentKey(1, 2, "P"),
    AgentKey(1, 5, "P"),
    AgentKey(2, 1),
]


def test_agent_keys_sort_by_case_prefix_number() -> None:
    assert sorted(UNSORTED_KEYS) == SORTED_KEYS
    assert AgentKey(1, 2, "P") < AgentKey(1, 5, "P") <= AgentKey(1, 5, "P")
    assert AgentKey(1, 10) > AgentKey(1, 9) and AgentKey(1, 10) >= AgentKey(1, 10)
    assert AgentKey(None, 10**6) < AgentKey(0, 0)
    with pytest.raises(TypeError):
        _ = AgentKey(1, 1) < (1, 1)


@pytest.mark.parametrize(
    "prefix",
    ["P1", "1", " P", "P ", "P-", "\u00c9", "_"],
    ids=[
        "digit-inside",
        "digit",
        "leading-space",
        "trailing-space",
        "dash",
        "non-ascii",
        "underscore",
    ],
)
def test_agent_key_prefix_must_be_letters(prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix must be ASCII letters"):
        AgentKey(None, 1, prefix)


def test_agent_key_prefix_must_be_a_string() -> None:
    with pytest.raises(ValueError, match="prefix"):
        AgentKey(None, 1, 5)  # type: ignore[arg-type]


_NAN_2x2 = np.array([[0.0, np.nan], [0.0, 0.0]])
_INF_2x2 = np.array([[0.0, 0.0], [-np.inf, 0.0]])

INVALID_TRACKS = {
    "nan-position": (dict(xy_m=_NAN_2x2), "xy_m"),
    "inf-position": (dict(xy_m=_INF_2x2), "xy_m"),
    "nan-velocity": (dict(velocity_mps=_NAN_2x2), "velocity_mps"),
    "inf-velocity": (dict(velocity_mps=_INF_2x2), "velocity_mps"),
    "nan-heading": (dict(heading_rad=np.array([0.0, np.nan])), "heading_rad"),
    "inf-heading": (dict(heading_rad=np.array([np.inf, 0.0])), "heading_rad"),
    "zero-width": (dict(width_m=0.0), "width_m"),
    "negative-length": (dict(length_m=-4.5), "length_m"),
    "nan-length": (dict(length_m=math.nan), "length_m"),
    "infinite-length": (dict(length_m=math.inf), "length_m"),
    "length-without-width": (dict(width_m=None), "length_m and width_m"),
    "width-without-length": (dict(length_m=None), "length_m and width_m"),
}


@pytest.mark.parametrize(
    ("overrides", "field"), list(INVALID_TRACKS.values()), ids=list(INVALID_TRACKS)
)
def test_track_rejects_non_finite_values_and_bad_boxes(
    overrides: dict[str, object], field: str
) -> None:
    with pytest.raises(ValueError, match=f"^track 4:P7: {field} "):
        _track(key=AgentKey(4, 7, "P"), **overrides)


def test_track_without_any_box_or_heading_is_valid() -> None:
    track = _track(agent_type=AgentType.PEDESTRIAN, **BOXLESS)
    assert track.heading_rad is None and track.length_m is None and track.width_m is None


# ---------------------------------------------------------------------------- faults


@dataclass(frozen=True)
class Bad:
    text: str | bytes
    line: int
    column_name: str | None
    reason: str  # a fragment of the message


PED_HEAD = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"
ROW1 = "1,1,100,car,1.0,2.0,0.5,0.0"
ROW2 = "1,2,200,car,1.1,2.0,0.5,0.0"

MALFORMED = {
    "empty-file": Bad("", 1, None, "empty file"),
    "blank-lines-only": Bad("\n \r\n\n", 1, None, "empty file"),
    "header-only": Bad(lines(PED_HEAD), 2, None, "no data rows"),
    "missing-columns": Bad(
        lines("track_id,frame_id,timestamp_ms,vx,vy", "1,1,100,0,0"),
        1,
        None,
        "missing required columns: x, y",
    ),
    "partial-box": Bad(
        lines(PED_HEAD + ",psi_rad", ROW1 + ",0.0"),
        1,
        None,
        "missing required columns: length, width (psi_rad present",
    ),
    "duplicate-column": Bad(lines(PED_HEAD + ",x", ROW1 + ",1"), 1, "x", "duplicate column"),
    "empty-column-name": Bad(lines(PED_HEAD + ",", ROW1 + ","), 1, None, "empty column name"),
    "too-few-fields": Bad(lines(PED_HEAD, ROW1, "1,2,200,car,1.1,2.0,0.5"), 3, None, "7 fields"),
    "too-many-fields": Bad(lines(PED_HEAD, ROW1 + ",9", ROW2), 2, None, "9 fields, the header"),
    "blank-line-between-rows": Bad(lines(PED_HEAD, ROW1, "", ROW2), 3, None, "empty line"),
    "not-a-number": Bad(lines(PED_HEAD, ROW1, "1,2,200,car,1.1,abc,0.5,0"), 3, "y", "'abc'"),
    "empty-value": Bad(lines(PED_HEAD, "1,1,100,car,,2.0,0.5,0.0"), 2, "x", "empty value"),
    "nan": Bad(lines(PED_HEAD, ROW1, "1,2,200,car,1.1,2.0,NaN,0"), 3, "vx", "not a finite"),
    "inf": Bad(lines(PED_HEAD, "1,1,100,car,1.0,2.0,0.5,-inf", ROW2), 2, "vy", "not a finite"),
    "underscore-digits": Bad(lines(PED_HEAD, "1,1,100,car,1_0,2.0,0.5,0.0"), 2, "x", "1_0"),
    "non-ascii-digit": Bad(lines(PED_HEAD, "1,1,100,car,\uff11,2.0,0.5,0.0"), 2, "x", "not a"),
    "fractional-track-id": Bad(
        lines(PED_HEAD, ROW1, "1.5,2,200,car,1,2,0,0"), 3, "track_id", "'1.5' is not an integer"
    ),  # noqa: E501
    "fractional-frame-id": Bad(
        lines(PED_HEAD, "1,1.5,150,car,1,2,0,0"), 2, "frame_id", "not an integer"
    ),  # noqa: E501
    "huge-timestamp": Bad(lines(PED_HEAD, "1,1,1e300,car,1,2,0,0"), 2, "timestamp_ms", "beyond"),
    "negative-frame-id": Bad(lines(PED_HEAD, "1,-1,-100,car,1,2,0,0"), 2, "frame_id", "negative"),
    "fractional-case-id": Bad(
        lines("case_id," + PED_HEAD, "1.0," + ROW1, "1.5," + ROW2), 3, "case_id", "not an integer"
    ),
    "zero-length": Bad(
        lines(V, "1,1,100,car,0,0,0,0,0,4.9,2.0", "1,2,200,car,0,0,0,0,0,0,2.0"), 3, "length", "> 0"
    ),
    "negative-width": Bad(lines(V, "1,1,100,car,0,0,0,0,0,4.9,-2.0"), 2, "width", "not > 0"),
    "nan-width": Bad(lines(V, "1,1,100,car,0,0,0,0,0,4.9,nan"), 2, "width", "not a finite"),
    "nan-heading": Bad(lines(V, "1,1,100,car,0,0,0,0,nan,4.9,2.0"), 2, "psi_rad", "not a finite"),
    "empty-agent-type": Bad(
        lines(PED_HEAD, ROW1, "1,2,200, ,1.1,2.0,0.5,0.0"), 3, "agent_type", "empty agent_type"
    ),  # noqa: E501
    "duplicate-frame": Bad(
        lines(PED_HEAD, ROW1, ROW2, "2,1,100,car,0,0,0,0", "1,2.0,200,car,0,0,0,0"),
        5,
        "frame_id",
        "track 1 frame 2 already on line 3",
    ),
    "duplicate-frame-in-case": Bad(
        lines("case_id," + PED_HEAD, "4," + ROW1, "5," + ROW1, "4," + ROW1),
        4,
        "frame_id",
        "track 4:1 frame 1 already on line 2",
    ),
    "timestamp-disagrees": Bad(
        lines(PED_HEAD, ROW1, "1,2,250,car,1.1,2.0,0.5,0.0", "1,3,300,car,1.2,2.0,0.5,0.0"),
        3,
        "timestamp_ms",
        "want 200",
    ),
    "timestamp-2ms-off": Bad(
        lines(PED_HEAD, ROW1, "1,2,202,car,1.1,2.0,0.5,0.0", "1,3,300,car,1.2,2.0,0.5,0.0"),
        3,
        "timestamp_ms",
        "does not match frame_id 2",
    ),
    "timestamp-offset-changes-within-case": Bad(
        lines(
            "case_id," + PED_HEAD,
            "1," + ROW1,
            "1," + ROW2,
            "2,1,1,5100,car,0,0,0,0",
            "2,1,2,5200,car,0,0,0,0",
            "2,1,3,300,car,0,0,0,0",
        ),
        6,
        "timestamp_ms",
        "offset 5000 ms of case 2",
    ),
    "not-utf8": Bad(
        lines(PED_HEAD, ROW1).encode() + b"1,2,200,c\xe9r,1.1,2.0,0.5,0.0\n", 3, None, "UTF-8"
    ),
    "quoted-field-spans-lines": Bad(
        lines(PED_HEAD, ROW1, '1,2,200,"car', '",1.1,2.0,0.5,0.0'), 3, None, "spans lines"
    ),
    "prefixed-fractional-track-id": Bad(
        lines(PED_HEAD, ROW1, "P1.5,2,200,car,1,2,0,0"), 3, "track_id", "not a track id: 'P1.5'"
    ),
    "prefixed-float-track-id": Bad(
        lines(PED_HEAD, "P1.0,1,100,car,1,2,0,0"), 2, "track_id", "not a track id: 'P1.0'"
    ),
    "letter-after-digits-track-id": Bad(
        lines(PED_HEAD, ROW1, ROW2, "1P,3,300,car,1,2,0,0"), 4, "track_id", "not a track id: '1P'"
    ),
    "letters-only-track-id": Bad(
        lines(PED_HEAD, "P,1,100,car,1,2,0,0"), 2, "track_id", "not a track id: 'P'"
    ),
    "space-inside-prefixed-track-id": Bad(
        lines(PED_HEAD, "P 1,1,100,car,1,2,0,0"), 2, "track_id", "not a track id: 'P 1'"
    ),
    "non-ascii-prefix": Bad(lines(PED_HEAD, "\u00c91,1,100,car,1,2,0,0"), 2, "track_id", "not a"),
    "prefixed-track-id-too-large": Bad(
        lines(PED_HEAD, f"P{2**53 + 2},1,100,car,1,2,0,0"), 2, "track_id", "larger than"
    ),
    "prefixed-case-id": Bad(
        lines("case_id," + PED_HEAD, "C1," + ROW1), 2, "case_id", "not a number: 'C1'"
    ),
    "prefixed-frame-id": Bad(lines(PED_HEAD, "1,F1,100,car,1,2,0,0"), 2, "frame_id", "'F1'"),
    "duplicate-frame-prefixed": Bad(
        lines(PED_HEAD, "P1,1,100,car,0,0,0,0", "1,1,100,car,0,0,0,0", "P1,1.0,100,car,0,0,0,0"),
        4,
        "frame_id",
        "track P1 frame 1 already on line 2",
    ),
    "empty-box-on-car": Bad(
        lines(V, "2,1,100,bicycle,0,0,0,0,,,", "1,1,100,car,0,0,0,0,,,"),
        3,
        "psi_rad",
        "agent_type 'car': only non-vehicle agents may leave the box empty",
    ),
    "empty-box-on-truck-challenge": Bad(
        lines("case_id," + V, "1,1,1,100,Truck,0,0,0,0,,,"), 2, "psi_rad", "agent_type 'Truck'"
    ),
    "empty-box-without-agent-type-column": Bad(
        lines(
            "track_id,frame_id,timestamp_ms,x,y,vx,vy,psi_rad,length,width", "1,1,100,0,0,0,0,,,"
        ),
        2,
        "psi_rad",
        "agent_type 'car' (the default: no agent_type column)",
    ),
    "empty-length-only": Bad(
        lines(V, "1,1,100,bicycle,0,0,0,0,0.5,,0.6"),
        2,
        "length",
        "empty length but psi_rad and width given",
    ),
    "empty-psi-only": Bad(
        lines(V, "1,1,100,pedestrian/bicycle,0,0,0,0,,1.00,0.60"), 2, "psi_rad", "empty psi_rad"
    ),
    "empty-length-and-width": Bad(
        lines(V, "1,1,100,bicycle,0,0,0,0,0.5,,"),
        2,
        "length",
        "empty length and width but psi_rad given",
    ),
    "empty-box-field-leftmost-column-reported": Bad(
        lines("width,length,psi_rad," + P, ",1.0,,1,1,100,bicycle,0,0,0,0"),
        2,
        "width",
        "empty psi_rad and width but length given",
    ),
    "track-box-then-empty": Bad(
        lines(V, "1,1,100,bicycle,0,0,0,0,0,2.00,0.80", "1,2,200,bicycle,0,0,0,0,,,"),
        3,
        "psi_rad",
        "track 1 has empty psi_rad, length and width here but psi_rad, length and width on "
        "line 2 (its first frame)",
    ),
    "track-empty-then-box-rows-unsorted": Bad(
        lines(
            "case_id," + V,
            "1,P3,2,200,bicycle,0,0,0,0,0,2.00,0.80",
            "1,P3,1,100,bicycle,0,0,0,0,,,",
        ),
        2,
        "psi_rad",
        "track 1:P3 has psi_rad, length and width here but empty psi_rad, length and width on "
        "line 3 (its first frame)",
    ),
    "empty-box-earliest-line-wins": Bad(
        lines(V, "1,1,100,car,0,0,0,0,,,", "1,2,200,car,oops,0,0,0,0,4.0,2.0"),
        2,
        "psi_rad",
        "agent_type 'car'",
    ),
    "bad-box-value-before-empty-box": Bad(
        lines(V, "1,1,100,bicycle,0,0,0,0,0,abc,2.0", "2,1,100,car,0,0,0,0,,,"),
        2,
        "length",
        "not a number: 'abc'",
    ),
    "earliest-line-wins-across-columns": Bad(
        lines(PED_HEAD, "1,1,100,car,1.0,oops,0.5,0.0", "1,2,200,car,bad,2.0,0.5,0.0"),
        2,
        "y",
        "'oops'",
    ),
}


@pytest.mark.parametrize("case", list(MALFORMED.values()), ids=list(MALFORMED))
def test_malformed_file_is_rejected_naming_line_and_column(tmp_path: Path, case: Bad) -> None:
    path = write(tmp_path, case.text)
    with pytest.raises(TrackFileError) as caught:
        read_recording(path)
    err = caught.value
    assert (err.line, err.column_name) == (case.line, case.column_name), str(err)
    assert case.reason in str(err)
    assert str(err).startswith(f"{path}: line {case.line}")
    if case.column_name is not None:
        assert err.column is not None
        header = case.text if isinstance(case.text, str) else case.text.decode("latin-1")
        names = [n.strip() for n in header.splitlines()[0].split(",")]
        assert names[err.column - 1] == case.column_name
        assert f"column {err.column} ({case.column_name})" in str(err)


def test_not_utf8_names_the_field(tmp_path: Path) -> None:
    err = pytest.raises(TrackFileError, read_recording, write(tmp_path, MALFORMED["not-utf8"].text))
    assert err.value.column == 4  # the agent_type field holds the bad byte


def test_track_file_error_is_a_value_error() -> None:
    assert issubclass(TrackFileError, ValueError)


# ---------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("text", list(ROUND_TRIP.values()), ids=list(ROUND_TRIP))
def test_csv_to_types_to_csv_is_byte_identical(tmp_path: Path, text: str) -> None:
    rec = read_recording(write(tmp_path, text, "in.csv"))
    out = tmp_path / "out.csv"
    write_recording(rec, out)
    assert out.read_bytes() == text.encode()
    assert read_recording(out) == rec


@pytest.mark.parametrize("fmt", list(TrackFormat), ids=[f.value for f in TrackFormat])
def test_writer_emits_the_dataset_column_order(tmp_path: Path, fmt: TrackFormat) -> None:
    want = {
        TrackFormat.VEHICLE: V,
        TrackFormat.PEDESTRIAN: P,
        TrackFormat.CHALLENGE_VEHICLE: "case_id," + V,
        TrackFormat.CHALLENGE_PEDESTRIAN: "case_id," + P,
    }[fmt]
    assert ",".join(columns_of(fmt)) == want
    rec = read_recording(write(tmp_path, CANONICAL[fmt.value]))
    assert format_recording(rec).splitlines()[0] == want


# Values on the file's grid (mm, mrad, cm) survive the decimal text exactly.
_milli = st.integers(-2_000_000, 2_000_000).map(lambda k: k / 1000)
_centi_pos = st.integers(1, 3000).map(lambda k: k / 100)


@st.composite
def recordings(draw: st.DrawFn) -> Recording:
    fmt = draw(st.sampled_from(list(TrackFormat)))
    n_tracks = draw(st.integers(1, 4))
    keys = draw(
        st.lists(
            st.tuples(
                st.integers(0, 3) if fmt.has_case else st.none(),
                st.integers(0, 10**6),
                st.sampled_from(["", "", "P", "B", "Ped"]),
            ),
            min_size=n_tracks,
            max_size=n_tracks,
            unique=True,
        )
    )
    offsets = {case: draw(st.integers(-(10**6), 10**6)) for case, _, _ in keys}
    tracks = []
    for case, track_id, prefix in keys:
        frames = np.array(
            sorted(draw(st.sets(st.integers(0, 200), min_size=1, max_size=12))), dtype=np.int64
        )
        n = len(frames)
        jitter = np.array(draw(st.lists(st.integers(-1, 1), min_size=n, max_size=n)))
        # the median offset of the case is what the reader measures against
        stamps = 100 * frames + offsets[case] + (jitter if n >= 3 and case is None else 0)
        grid = st.lists(_milli, min_size=2 * n, max_size=2 * n)
        agent_type = draw(st.sampled_from(list(AgentType)))
        # vehicle formats: a non-vehicle track may have no heading and no box
        boxed = fmt.has_box and (agent_type.is_vehicle or draw(st.booleans()))
        tracks.append(
            Track(
                key=AgentKey(case, track_id, prefix),
                agent_type=agent_type,
                frame_ids=frames,
                timestamp_ms=stamps.astype(np.int64),
                xy_m=np.array(draw(grid)).reshape(n, 2),
                velocity_mps=np.array(draw(grid)).reshape(n, 2),
                heading_rad=np.array(draw(grid)[:n]) if boxed else None,
                length_m=draw(_centi_pos) if boxed else None,
                width_m=draw(_centi_pos) if boxed else None,
            )
        )
    tracks.sort(key=lambda t: t.key)
    return Recording("generated", fmt, tuple(tracks))


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(rec=recordings(), seed=st.integers(0, 2**32 - 1))
def test_types_to_csv_to_types_is_equal_and_order_free(
    tmp_path: Path, rec: Recording, seed: int
) -> None:
    path = tmp_path / "generated.csv"
    try:
        write_recording(rec, path)
    except ValueError as exc:
        # only the jittered timestamps may be refused, and only when they drift > 1 ms
        assert "timestamps disagree" in str(exc)
        return
    assert read_recording(path) == rec
    shuffled = list(rec.tracks)
    np.random.default_rng(seed).shuffle(shuffled)
    again = Recording("other name", rec.format, tuple(shuffled))
    assert format_recording(again) == path.read_text()


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    row=st.integers(1, 4),
    field=st.integers(0, 10),
    value=st.text(alphabet=st.sampled_from('0123456789.-+eE,"nainf _ \t\x00é'), max_size=6),
)
def test_any_corrupted_field_reads_or_fails_as_track_file_error(
    tmp_path: Path, row: int, field: int, value: str
) -> None:
    rows = VEHICLE.splitlines()
    fields = rows[row].split(",")
    fields[field] = value
    rows[row] = ",".join(fields)
    path = write(tmp_path, "\n".join(rows) + "\n", "fuzz.csv")
    try:
        rec = read_recording(path)
    except TrackFileError as err:
        assert 1 <= err.line <= len(rows)
        assert err.column is None or 1 <= err.column <= 11
        return
    for t in rec.tracks:
        assert np.isfinite(t.xy_m).all() and np.isfinite(t.velocity_mps).all()
        assert t.heading_rad is not None and np.isfinite(t.heading_rad).all()
        assert t.length_m is not None and t.length_m > 0 and math.isfinite(t.length_m)


# ---------------------------------------------------------------------------- writer


def _track(**overrides: object) -> Track:
    fields: dict[str, object] = dict(
        key=AgentKey(None, 1),
        agent_type=AgentType.CAR,
        frame_ids=np.array([1, 2]),
        timestamp_ms=np.array([100, 200]),
        xy_m=np.zeros((2, 2)),
        velocity_mps=np.zeros((2, 2)),
        heading_rad=np.zeros(2),
        length_m=4.5,
        width_m=1.8,
    )
    fields.update(overrides)
    return Track(**fields)  # type: ignore[arg-type]


def _made_nan_after_construction() -> Track:
    track = _track()
    track.xy_m[0, 1] = np.nan  # Track checked it when made; its arrays stay the caller's
    return track


BOXLESS = dict(heading_rad=None, length_m=None, width_m=None)

UNWRITABLE = {
    "no-tracks": (TrackFormat.VEHICLE, (), "no tracks"),
    "vehicle-without-heading": (TrackFormat.VEHICLE, (_track(heading_rad=None),), "needs heading"),
    "boxless-car": (TrackFormat.VEHICLE, (_track(**BOXLESS),), "needs heading_rad"),
    "boxless-truck-challenge": (
        TrackFormat.CHALLENGE_VEHICLE,
        (_track(key=AgentKey(1, 1), agent_type=AgentType.TRUCK, **BOXLESS),),
        "needs heading_rad",
    ),
    "pedestrian-heading-without-box": (
        TrackFormat.VEHICLE,
        (_track(agent_type=AgentType.PEDESTRIAN, length_m=None, width_m=None),),
        "needs heading_rad",
    ),
    "pedestrian-with-heading": (TrackFormat.PEDESTRIAN, (_track(),), "would be lost"),
    "nan-position": (TrackFormat.VEHICLE, (_made_nan_after_construction(),), "non-finite"),
    "duplicate-key": (TrackFormat.VEHICLE, (_track(), _track()), "duplicate key"),
    "case-outside-challenge": (TrackFormat.VEHICLE, (_track(key=AgentKey(1, 1)),), "case_id"),
    "no-case-in-challenge": (TrackFormat.CHALLENGE_VEHICLE, (_track(),), "case_id"),
    "float-frame-ids": (
        TrackFormat.VEHICLE,
        (_track(frame_ids=np.array([1.0, 2.0]), timestamp_ms=np.array([100.0, 200.0])),),
        "integer arrays",
    ),
    "timestamps-off-10hz": (
        TrackFormat.VEHICLE,
        (_track(frame_ids=np.array([1, 2, 3]), timestamp_ms=np.array([100, 200, 350]),
                xy_m=np.zeros((3, 2)), velocity_mps=np.zeros((3, 2)), heading_rad=np.zeros(3)),),
        "timestamps disagree",
    ),
}  # fmt: skip


@pytest.mark.parametrize(
    ("fmt", "tracks", "reason"), list(UNWRITABLE.values()), ids=list(UNWRITABLE)
)
def test_writer_refuses_what_the_reader_would_reject_leaving_the_old_file(
    tmp_path: Path, fmt: TrackFormat, tracks: tuple[Track, ...], reason: str
) -> None:
    path = write(tmp_path, VEHICLE)
    with pytest.raises(ValueError, match=reason.replace("(", r"\(")):
        write_recording(Recording("x", fmt, tracks), path)
    assert path.read_text() == VEHICLE
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tracks.csv"]  # no temporary left


def test_writer_writes_empty_box_fields_for_a_boxless_non_vehicle_track(tmp_path: Path) -> None:
    tracks = (
        _track(key=AgentKey(None, 4, "P"), agent_type=AgentType.PEDESTRIAN_BICYCLE, **BOXLESS),
        _track(),
    )
    text = format_recording(Recording("x", TrackFormat.VEHICLE, tracks))
    assert text == lines(
        V,
        "1,1,100,car,0.000,0.000,0.000,0.000,0.000,4.50,1.80",
        "1,2,200,car,0.000,0.000,0.000,0.000,0.000,4.50,1.80",
        "P4,1,100,pedestrian/bicycle,0.000,0.000,0.000,0.000,,,",
        "P4,2,200,pedestrian/bicycle,0.000,0.000,0.000,0.000,,,",
    )
    assert read_recording(write(tmp_path, text)).tracks == tuple(reversed(tracks))


def test_writer_chunks_mixing_boxed_and_boxless_rows_match_one_chunk() -> None:
    rec = read_recording_from_text(CHALLENGE_VEHICLE_BOXLESS)
    for chunk_rows in (1, 2, 3, 100):
        assert "".join(iter_csv_chunks(rec, chunk_rows)) == CHALLENGE_VEHICLE_BOXLESS


def test_writer_creates_parent_folders_with_ordinary_permissions(tmp_path: Path) -> None:
    rec = read_recording(write(tmp_path, PEDESTRIAN))
    out = tmp_path / "a" / "b" / "tracks.csv"
    write_recording(rec, out)
    assert out.read_text() == PEDESTRIAN
    umask = os.umask(0o022)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() would make it, not 0o600


# ---------------------------------------------------------------------------- inspect


def _long_track_file(n_frames: int) -> str:
    rows = [f"1,{f},{100 * f},car,{0.5 * f:.3f},0.000,5.000,0.000" for f in range(1, n_frames + 1)]
    rows.append("2,3,300,bicycle,0,0,0,0")
    return lines(P, *rows)


def test_inspect_counts(tmp_path: Path) -> None:
    info = inspect_file(write(tmp_path, _long_track_file(45)))
    assert info["errors"] == [] and info["warnings"] == []
    assert info["format"] == "pedestrian"
    assert info["cases"] is None
    assert (info["tracks"], info["rows"], info["frames"]) == (2, 46, 45)
    assert info["agent_types"] == {"bicycle": 1, "car": 1}
    assert info["duration_s"] == 4.4
    assert info["samples"] == 2  # (45 - 40) // 5 + 1 windows of the car, none of the bicycle


def test_inspect_sums_frames_and_duration_over_cases(tmp_path: Path) -> None:
    info = inspect_file(write(tmp_path, CHALLENGE_VEHICLE_FLOAT_IDS))
    assert (info["cases"], info["tracks"], info["frames"], info["duration_s"]) == (2, 3, 3, 0.1)
    assert info["extra_columns"] == [] and info["defaulted_agent_type"] is False


def test_inspect_reports_a_bad_file_without_raising(tmp_path: Path) -> None:
    bad = MALFORMED["timestamp-disagrees"]
    path = write(tmp_path, bad.text)
    info = inspect_file(path)
    assert info["format"] == "pedestrian"  # the header still told it
    assert info["tracks"] is None and info["samples"] is None
    assert len(info["errors"]) == 1 and f"{path}: line 3, column 3" in info["errors"][0]


@pytest.mark.parametrize("name", ["missing.csv", "."], ids=["missing", "directory"])
def test_inspect_reports_an_unreadable_path_without_raising(tmp_path: Path, name: str) -> None:
    info = inspect_file(tmp_path / name)
    assert info["format"] is None and len(info["errors"]) == 1


# ---------------------------------------------------------------------------- big files

BIG_ROWS = 40_000  # about 2.5 MB: several of pyarrow's blocks


def _big_rows() -> list[str]:
    """BIG_ROWS canonical vehicle rows, 100 frames per track."""
    return [
        f"{i // 100},{i % 100 + 1},{100 * (i % 100 + 1)},car,{i % 100:.3f},0.000,1.000,0.000,"
        "0.000,4.50,1.80"
        for i in range(BIG_ROWS)
    ]


def test_big_crlf_file_with_trailing_blank_lines_reads_every_row(tmp_path: Path) -> None:
    text = "\ufeff" + "\r\n".join([V, *_big_rows()]) + "\r\n\r\n \t\r\n\r\n"
    rec = read_recording(write(tmp_path, text))
    assert len(rec.tracks) == BIG_ROWS // 100
    assert sum(len(t) for t in rec.tracks) == BIG_ROWS
    last = rec.tracks[-1]
    assert last.key == AgentKey(None, BIG_ROWS // 100 - 1)
    assert (int(last.frame_ids[-1]), float(last.xy_m[-1, 0])) == (100, 99.0)


BIG_FAULTS = {  # row index -> its replacement, and the fault (line = index + 2)
    "empty-line-first": ({0: ""}, 2, None, "empty line between rows"),
    "empty-line-late": ({BIG_ROWS - 3: ""}, BIG_ROWS - 1, None, "empty line between rows"),
    "blank-line-late": ({30_000: " \t"}, 30_002, None, "empty line between rows"),
    "empty-line-after-a-bad-value": (
        {100: "1,1,100,car,abc,0,0,0,0,4.5,1.8", 30_000: ""},
        30_002,
        None,
        "empty line between rows",
    ),
    "too-few-fields-late": ({35_000: "350,1,100,car,0,0,0,0,0,4.5"}, 35_002, None, "10 fields"),
    "bad-value-late": ({25_000: "250,1,100,car,0,0,0,x1,0,4.5,1.8"}, 25_002, "vy", "'x1'"),
    "fractional-id-last-row": (
        {BIG_ROWS - 1: "1.5,1,100,car,0,0,0,0,0,4.5,1.8"},
        BIG_ROWS + 1,
        "track_id",
        "'1.5' is not an integer",
    ),
    "duplicate-frame-late": (
        {BIG_ROWS - 2: "399,100,10000,car,0,0,0,0,0,4.5,1.8"},
        BIG_ROWS + 1,
        "frame_id",
        f"track 399 frame 100 already on line {BIG_ROWS}",
    ),
}


@pytest.mark.parametrize(
    ("changes", "line", "column_name", "reason"), list(BIG_FAULTS.values()), ids=list(BIG_FAULTS)
)
def test_big_crlf_file_faults_name_their_line(
    tmp_path: Path, changes: dict[int, str], line: int, column_name: str | None, reason: str
) -> None:
    rows = _big_rows()
    for i, row in changes.items():
        rows[i] = row
    path = write(tmp_path, "\r\n".join([V, *rows]) + "\r\n\r\n")
    with pytest.raises(TrackFileError) as caught:
        read_recording(path)
    assert (caught.value.line, caught.value.column_name) == (line, column_name), str(caught.value)
    assert reason in str(caught.value)


def test_a_row_longer_than_a_pyarrow_block_reads(tmp_path: Path) -> None:
    rows = VEHICLE.splitlines()
    note = ["note"] + ["x" * (3 << 20)] + [""] * (len(rows) - 2)
    text = lines(*(f"{row},{n}" for row, n in zip(rows, note)))
    rec = read_recording(write(tmp_path, text))
    assert rec.tracks == read_recording(write(tmp_path, VEHICLE, "canonical.csv")).tracks
    assert rec.extra_columns == ("note",)


def test_quoted_fields_read_as_unquoted(tmp_path: Path) -> None:
    text = lines(
        '"track_id",frame_id,timestamp_ms,agent_type,x,y,vx,vy',
        '"1",5,500,"pedestrian/bicycle",990.500,1001.250,0.500,1.000',
        '1,"6",600,pedestrian/bicycle,"990.550",1001.350,0.500,1.000',
        '3,6,600,pedestrian/bicycle,980.000,1000.000,-1.200,"0.000"',
    )
    want = read_recording(write(tmp_path, PEDESTRIAN, "canonical.csv"))
    assert read_recording(write(tmp_path, text)) == want


def test_fields_padded_with_any_whitespace_str_strip_removes_read(tmp_path: Path) -> None:
    # no-break space, ideographic space, information separator: str.strip() removes
    # them all (float() refuses the last); the value is what is left
    text = lines(
        P,
        "\xa0P1,5,500,pedestrian/bicycle,990.500\u3000,1001.250,0.500,1.000",
        "P1 ,6,600,pedestrian/bicycle,990.550,\xa01001.350,0.500\x1c,1.000",
        "P12,6,600,pedestrian/bicycle,980.000,1000.000,\x1f-1.200,0.000",
    )
    want = read_recording(write(tmp_path, PEDESTRIAN_PREFIXED, "canonical.csv"))
    assert read_recording(write(tmp_path, text)) == want
