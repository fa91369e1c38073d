"""INTERACTION track files: what the format is, shared by the reader and the writer.

Variants, told apart by the header (columns in any order):

    vehicle               track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width
    pedestrian/bicycle    track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy
    challenge_vehicle     case_id, then the vehicle columns
    challenge_pedestrian  case_id, then the pedestrian columns

- Columns beyond these (e.g. `acc_long`, `acc_lat`) may follow; they are not ours.
- `agent_type` may be missing: vehicle files then hold `car`s, pedestrian files
  `pedestrian/bicycle`s (the only type the dataset uses in each).
- Track ids may carry a letter prefix (`P1`, `P12`: INTERACTION pedestrian/bicycle
  tracks): ASCII letters then digits, kept in `AgentKey.prefix`.
- Vehicle-format rows of a non-vehicle agent may leave psi_rad, length and width
  all three empty (prediction-challenge files do).
- 10 Hz: timestamp_ms = 100 * frame_id + a constant offset per file (per case in
  challenge files), to 1 ms.
- Our precision when writing: x, y, vx, vy, psi_rad to 3 decimals (mm, mm/s,
  mrad), length and width to 2 (cm).
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from typing import Final

import numpy as np

from replay.arrays import FloatArray, IntArray
from replay.types import FRAME_PERIOD_MS, AgentType, TrackFormat

# Column names and orders as the dataset spells them: INTERACTION "details and
# format" page and the `Key` class of the dataset's python/utils/dataset_reader.py.
CASE_ID: Final = "case_id"
TRACK_ID: Final = "track_id"
FRAME_ID: Final = "frame_id"
TIMESTAMP_MS: Final = "timestamp_ms"
AGENT_TYPE: Final = "agent_type"
VEHICLE_COLUMNS: Final = (
    TRACK_ID, FRAME_ID, TIMESTAMP_MS, AGENT_TYPE, "x", "y", "vx", "vy", "psi_rad", "length", "width"
)  # fmt: skip
# Pedestrian/bicycle files carry no yaw and no box (same source).
PEDESTRIAN_COLUMNS: Final = VEHICLE_COLUMNS[:8]
BOX_COLUMNS: Final = ("psi_rad", "length", "width")
# The prediction-challenge files prefix every row with the case it belongs to;
# track ids restart in every case (INTERACTION prediction challenge data format).
CHALLENGE_PREFIX: Final = (CASE_ID,)
ID_COLUMNS: Final = (CASE_ID, TRACK_ID, FRAME_ID)

# The agent type each kind of published file uses (vehicle_tracks_*.csv: car;
# pedestrian_tracks_*.csv: pedestrian/bicycle): the defaults where the column is missing.
DEFAULT_VEHICLE_TYPE: Final = AgentType.CAR
DEFAULT_PEDESTRIAN_TYPE: Final = AgentType.PEDESTRIAN_BICYCLE
# agent_type spellings (stripped, lower case) the dataset defines; any other is OTHER.
KNOWN_TYPES: Final = {t.value: t for t in AgentType if t is not AgentType.OTHER}

# 10 Hz, timestamp_ms = 100 * frame_id in the published files (dataset paper, see
# replay/types.py). Ours: any constant offset per file (per case in challenge
# files) and 1 ms of rounding are accepted.
TIMESTAMP_TOLERANCE_MS: Final = 1.0
# Ids go through float64 (challenge files write `1.0`): exact up to 2**53.
MAX_ID: Final = 2**53

# Ours (the project's fixed precision): mm, mm/s, mrad; cm for the box.
XY_DECIMALS: Final = 3  # x, y, vx, vy, psi_rad
BOX_DECIMALS: Final = 2  # length, width


def columns_of(track_format: TrackFormat) -> tuple[str, ...]:
    """The dataset's column order for a format: what `write_recording` emits."""
    base = VEHICLE_COLUMNS if track_format.has_box else PEDESTRIAN_COLUMNS
    return CHALLENGE_PREFIX + base if track_format.has_case else base


def format_of(has_case: bool, has_box: bool) -> TrackFormat:
    if has_case:
        return TrackFormat.CHALLENGE_VEHICLE if has_box else TrackFormat.CHALLENGE_PEDESTRIAN
    return TrackFormat.VEHICLE if has_box else TrackFormat.PEDESTRIAN


def agent_type_of(raw: str) -> AgentType:
    """The AgentType of an agent_type field as written (any case, spaces around)."""
    return KNOWN_TYPES.get(raw.strip().lower(), AgentType.OTHER)


class TrackFileError(ValueError):
    """A track file that cannot be read. `line` is 1-based (the header is line 1);
    `column` is the 1-based field number and `column_name` its header name, both
    None where the fault is not in one field (empty file, missing columns)."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        line: int,
        reason: str,
        column: int | None = None,
        column_name: str | None = None,
    ) -> None:
        self.path = str(path)
        self.line = line
        self.column = column
        self.column_name = column_name
        self.reason = reason
        where = f"line {line}"
        if column is not None:
            where += f", column {column}" + (f" ({column_name})" if column_name else "")
        super().__init__(f"{self.path}: {where}: {reason}")


@dataclass(frozen=True)
class Header:
    """A parsed header: the format it implies and where each known column sits.

    names: every header name in file order (stripped, lower case); index: known
    column name -> 0-based field index; extra_columns: the names we do not read.
    """

    format: TrackFormat
    names: tuple[str, ...]
    index: dict[str, int]
    extra_columns: tuple[str, ...]

    @property
    def has_agent_type(self) -> bool:
        return AGENT_TYPE in self.index

    def column(self, name: str) -> tuple[int, str]:
        """(1-based field number, name) for error messages."""
        return self.index[name] + 1, name


def parse_header(line: str, path: str | os.PathLike[str] = "<text>") -> Header:
    """Tell the format from a header line (BOM already removed)."""
    if not line.strip():
        raise TrackFileError(path, 1, "empty header line")
    try:
        fields = next(csv.reader([line], strict=True))
    except csv.Error as exc:
        raise TrackFileError(path, 1, f"unreadable header: {exc}") from None
    names = tuple(f.strip().lower() for f in fields)
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        if not name:
            raise TrackFileError(path, 1, "empty column name", i + 1)
        if name in names[:i]:
            raise TrackFileError(path, 1, f"duplicate column name {name!r}", i + 1, name)
        if name in VEHICLE_COLUMNS or name == CASE_ID:
            index[name] = i
    required = [c for c in PEDESTRIAN_COLUMNS if c != AGENT_TYPE]
    box_present = [c for c in BOX_COLUMNS if c in index]
    if box_present:
        required += BOX_COLUMNS
    missing = [c for c in required if c not in index]
    if missing:
        hint = (
            f" ({', '.join(box_present)} present: a vehicle file needs psi_rad, length, width)"
            if box_present and set(missing) <= set(BOX_COLUMNS)
            else ""
        )
        raise TrackFileError(path, 1, f"missing required columns: {', '.join(missing)}{hint}")
    extra = tuple(n for n in names if n not in index)
    return Header(format_of(CASE_ID in index, bool(box_present)), names, index, extra)


def _group_medians(values: FloatArray, groups: IntArray) -> FloatArray:
    """Per-row lower median of `values` over the rows sharing its group label."""
    order = np.lexsort((values, groups))
    g = groups[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    ends = np.r_[starts[1:], len(g)]
    medians = values[order][starts + (ends - starts - 1) // 2]
    out = np.empty_like(values)
    out[order] = np.repeat(medians, ends - starts)
    return out


def timestamp_offset_ms(
    frame_ids: IntArray, timestamp_ms: FloatArray, groups: IntArray
) -> FloatArray:
    """(N,) per-row offset of its group (file, or case): the lower median of
    timestamp_ms - 100 * frame_id over the group, so that one bad row is the one
    reported, not every row measured against it."""
    return _group_medians(timestamp_ms - FRAME_PERIOD_MS * frame_ids.astype(np.float64), groups)
