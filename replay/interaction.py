"""INTERACTION track files: the one adapter between their CSV columns and our types.

Everything a raw file can vary in is normalised here, once; downstream code sees
`Recording` / `Track` only, never a CSV column name.

Accepted variants, told apart by the header (columns in any order):

    vehicle               track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width
    pedestrian/bicycle    track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy
    challenge_vehicle     case_id, then the vehicle columns
    challenge_pedestrian  case_id, then the pedestrian columns

- Columns beyond these (e.g. `acc_long`, `acc_lat`) are accepted, left unread and
  named in `Recording.extra_columns`.
- A file without `agent_type` is accepted: every track of a vehicle-format file is
  read as `car`, of a pedestrian-format file as `pedestrian/bicycle` (the only
  type the dataset uses in each), and `Recording.defaulted_agent_type` is True.
- agent_type values that are not INTERACTION types are read as `other`, counted,
  and reported as warnings (`read_recording_with_warnings`, `inspect_file`).
- Tolerated: a UTF-8 BOM, CRLF (or CR) line endings, whitespace around fields and
  names, upper-case column names and agent types, trailing empty lines, ids
  written as floats (`1.0`, as the prediction-challenge files do), rows in any
  order, quoted fields.
- Track ids written with a letter prefix (`P1`, `P12`: INTERACTION pedestrian/
  bicycle tracks) are accepted in any file: ASCII letters then digits, kept in
  `AgentKey.prefix` (`P12` and `12` are different tracks).
- Vehicle-format rows of a non-vehicle agent_type (pedestrian/bicycle, ..., other)
  may leave psi_rad, length and width all three empty (prediction-challenge
  files do): that track has heading_rad, length_m and width_m None.
- A track's agent type and box are those of its first frame; a box or type that
  changes between rows is accepted (with a warning).

Rejected with `TrackFileError` (a ValueError naming file, 1-based line with the
header as line 1, and column), checked in this order, each over the whole file,
reporting the earliest offending line (then the leftmost column) of the first
check that fails:
  1. text and header: not UTF-8, empty file, no data rows, missing required
     columns (named), duplicate or empty column names;
  2. structure: a wrong field count, an empty line between rows;
  3. values: a field that is not a plain decimal number (empty, `abc`, `1_0`),
     NaN or inf, a track_id that is neither that nor letters then digits
     (`P1.5`, `1P`), an empty agent_type; empty box fields that are not all three
     of a row, or on a car/truck row (also where agent_type defaults to car);
  4. ranges: an id that is not a non-negative integer (`1.5`), length or width
     <= 0, a timestamp beyond +-2**53 ms;
  5. a duplicate (case, track, frame);
  6. a track with box fields on some rows and empty ones on others (reported on
     the earliest row that differs from the track's first frame);
  7. a timestamp that disagrees with its frame id at 10 Hz.
Nothing is returned unless every row passed: the file is parsed completely,
then built.

Writing emits the dataset's own column order for the recording's format, rows
sorted by (case_id,) track id prefix, track_id, frame_id, with fixed formatting
(x, y, vx, vy, psi_rad to 3 decimals, i.e. millimetres and milliradians; length,
width to 2; ids and timestamps as integers, a track id after its prefix; empty
psi_rad, length, width for a track without a box; `\\n` line ends), so the bytes
are a pure function of the data (of the float values: as with printf, a value that rounds
to zero from below is written `-0.000`, so a file that has such fields keeps
them through a read and a write). Extra columns are not written; a file read
without agent_type is written with it.
"""

from __future__ import annotations

import csv
import gc
import logging
import math
import operator
import os
import re
import secrets
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from itertools import chain
from pathlib import Path
from typing import Any, Final

import numpy as np

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import (
    FRAME_PERIOD_MS,
    AgentKey,
    AgentType,
    Recording,
    Track,
    TrackFormat,
)

log = logging.getLogger(__name__)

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

# 10 Hz, timestamp_ms = 100 * frame_id in the published files (dataset paper, see
# replay/types.py). Ours: any constant offset per file (per case in challenge
# files) and 1 ms of rounding are accepted.
TIMESTAMP_TOLERANCE_MS: Final = 1.0
# Ids go through float64 (challenge files write `1.0`): exact up to 2**53.
MAX_ID: Final = 2**53

# INTERACTION pedestrian/bicycle files write track ids with a letter prefix (`P1`,
# `P12`; the dataset's python/utils/dataset_reader.py keeps them as strings). Ours:
# ASCII letters then ASCII digits, accepted in the track_id column of any file.
_PREFIXED_ID: Final = re.compile(r"\s*([A-Za-z]+)([0-9]+)\s*")
_LETTER: Final = re.compile(r"[A-Za-z]")

# Ours (the project's fixed precision): mm, mm/s, mrad; cm for the box.
XY_DECIMALS: Final = 3  # x, y, vx, vy, psi_rad
BOX_DECIMALS: Final = 2  # length, width
_CHUNK_ROWS: Final = 65536
_FIELD_FORMATS: Final = {
    CASE_ID: "%d",
    TRACK_ID: "%s",  # prefix and number, formatted per track
    FRAME_ID: "%d",
    TIMESTAMP_MS: "%d",
    AGENT_TYPE: "%s",
    "length": f"%.{BOX_DECIMALS}f",
    "width": f"%.{BOX_DECIMALS}f",
}  # every other column: XY_DECIMALS


def columns_of(track_format: TrackFormat) -> tuple[str, ...]:
    """The dataset's column order for a format: what `write_recording` emits."""
    base = VEHICLE_COLUMNS if track_format.has_box else PEDESTRIAN_COLUMNS
    return CHALLENGE_PREFIX + base if track_format.has_case else base


def format_of(has_case: bool, has_box: bool) -> TrackFormat:
    if has_case:
        return TrackFormat.CHALLENGE_VEHICLE if has_box else TrackFormat.CHALLENGE_PEDESTRIAN
    return TrackFormat.VEHICLE if has_box else TrackFormat.PEDESTRIAN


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


# ---------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class _Rows:
    """Every data row of a file, one array per column, in file order. N rows."""

    line: IntArray  # (N,) 1-based line numbers
    case: IntArray | None
    track: IntArray  # (N,) the number of the track id
    prefix: IntArray  # (N,) index into prefixes; index order is string order
    prefixes: tuple[str, ...]  # distinct track id prefixes, sorted ("" for plain numbers)
    frame: IntArray
    timestamp_ms: FloatArray
    agent_code: IntArray  # (N,) index into agent_raw
    agent_raw: tuple[str, ...]  # distinct agent_type values as written
    values: dict[str, FloatArray]  # x, y, vx, vy (+ psi_rad, length, width: NaN where empty)
    box_empty: BoolArray | None  # (N,) psi_rad, length and width all empty; None: no such row


_KNOWN_TYPES: Final = {t.value: t for t in AgentType if t is not AgentType.OTHER}


def _agent_type_of(raw: str) -> AgentType:
    return _KNOWN_TYPES.get(raw.strip().lower(), AgentType.OTHER)


def _value_problem(text: str) -> str | None:
    """Why a field is not a plain finite decimal number, or None if it is.
    The slow twin of the vectorised conversion, used only to locate a fault."""
    s = text.strip()
    if not s:
        return "empty value"
    if "_" in s or not s.isascii():
        return f"not a number: {text!r}"
    try:
        v = float(s)
    except ValueError:
        return f"not a number: {text!r}"
    if not math.isfinite(v):
        return f"not a finite number: {text!r}"
    return None


def _convert_floats(values: list[str], strict_chars: bool) -> tuple[FloatArray | None, int]:
    """(array, -1), or (None, index of the first bad value)."""
    try:
        out = np.fromiter(map(float, values), np.float64, len(values))
    except ValueError:
        out = None
    if out is not None:
        finite = np.isfinite(out)
        bad = -1 if finite.all() else int(np.argmin(finite))
        if strict_chars:  # only when the body has '_' or non-ASCII somewhere
            joined = "".join(values)
            if "_" in joined or not joined.isascii():
                odd = next(i for i, v in enumerate(values) if "_" in v or not v.isascii())
                bad = odd if bad < 0 else min(bad, odd)
        if bad < 0:
            return out, -1
    return None, next(i for i, v in enumerate(values) if _value_problem(v) is not None)


def _decode(path: Path, data: bytes) -> str:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line_start = data.rfind(b"\n", 0, exc.start) + 1
        line = data.count(b"\n", 0, exc.start) + 1
        column = data.count(b",", line_start, exc.start) + 1
        raise TrackFileError(path, line, f"not UTF-8 text (byte {exc.start})", column) from None
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def _body_fields(
    path: Path, body: list[str], n_fields: int, quoted: bool
) -> Iterator[tuple[int, list[str]]]:
    """(first row index, flat field list) per chunk of rows; checks field counts first."""
    if quoted:
        rows: list[list[str]] = []
        reader = csv.reader(body, strict=True)
        was_enabled = gc.isenabled()
        gc.disable()  # a million small lists would trigger collection after collection
        try:
            while True:
                try:
                    row = next(reader)
                except StopIteration:
                    break
                except csv.Error as exc:
                    raise TrackFileError(
                        path, reader.line_num + 1, f"unreadable row: {exc}"
                    ) from None
                if reader.line_num != len(rows) + 1:
                    raise TrackFileError(path, len(rows) + 2, "quoted field spans lines")
                rows.append(row)
        finally:
            if was_enabled:
                gc.enable()
        counts = np.fromiter(map(len, rows), np.int64, len(rows))
    else:
        count = operator.methodcaller("count", ",")
        counts = np.fromiter(map(count, body), np.int64, len(body)) + 1
    wrong = np.flatnonzero(counts != n_fields)
    if len(wrong):
        i = int(wrong[0])
        if not body[i].strip():
            raise TrackFileError(path, i + 2, "empty line between rows")
        raise TrackFileError(path, i + 2, f"{counts[i]} fields, the header has {n_fields}")
    for a in range(0, len(body), _CHUNK_ROWS):
        b = min(a + _CHUNK_ROWS, len(body))
        if quoted:
            yield a, list(chain.from_iterable(rows[a:b]))
        else:
            yield a, ",".join(body[a:b]).split(",")


def _track_id_problem(text: str) -> str | None:
    """`_value_problem` for the track_id column, which also takes `P12`-style ids."""
    if _PREFIXED_ID.fullmatch(text):
        return None
    if _LETTER.search(text):
        try:
            float(text.strip())
        except ValueError:
            return f"not a track id: {text!r} (want a number, or letters then digits like P12)"
    return _value_problem(text)


def _split_prefixes(values: list[str]) -> tuple[list[str], list[str]]:
    """(prefix per value, the value without it): `P12` gives ("P", "12"); a value
    that is not letters then digits is left whole, with prefix ""."""
    prefixes: list[str] = []
    numbers: list[str] = []
    for v in values:
        m = _PREFIXED_ID.fullmatch(v)
        prefixes.append(m[1] if m else "")
        numbers.append(m[2] if m else v)
    return prefixes, numbers


def _parse_rows(
    path: Path, header: Header, body: list[str], quoted: bool, strict_chars: bool
) -> _Rows:
    n_fields = len(header.names)
    numeric = [c for c in header.index if c != AGENT_TYPE]
    box = BOX_COLUMNS if header.format.has_box else ()
    parts: dict[str, list[FloatArray]] = {c: [] for c in numeric}
    agent_index: dict[str, int] = {}  # raw value as written -> code
    agent_parts: list[IntArray] = []
    prefix_index: dict[str, int] = {"": 0}  # track id prefix -> code
    prefix_parts: list[IntArray] = []
    empty_parts: list[BoolArray] = []  # per chunk: rows whose box fields are all empty
    for start, flat in _body_fields(path, body, n_fields, quoted):
        n_chunk = len(flat) // n_fields
        faults: list[tuple[int, int, str]] = []  # (row, field index, reason)
        blank: dict[str, BoolArray] = {}  # box column -> rows where it is empty
        for name in numeric:
            j = header.index[name]
            column = flat[j::n_fields]
            problem = _value_problem
            if name == TRACK_ID:
                problem = _track_id_problem
                prefix_codes = np.zeros(n_chunk, np.int64)
                if _LETTER.search("".join(column)):  # letters only in `1e3`, `nan`, `P12`
                    prefixes, column = _split_prefixes(column)
                    for p in set(prefixes) - prefix_index.keys():
                        prefix_index[p] = len(prefix_index)
                    prefix_codes = np.fromiter(
                        map(prefix_index.__getitem__, prefixes), np.int64, n_chunk
                    )
                prefix_parts.append(prefix_codes)
            arr, bad = _convert_floats(column, strict_chars)
            if arr is None and name in box:  # empty box fields: allowed together, see below
                empty = np.fromiter((not v.strip() for v in column), bool, n_chunk)
                if empty.any():
                    blank[name] = empty
                    filled = ["0" if e else v for v, e in zip(column, empty.tolist())]
                    arr, bad = _convert_floats(filled, strict_chars)
                    if arr is not None:
                        arr[empty] = np.nan
            if arr is None:
                value = flat[bad * n_fields + j]
                faults.append((start + bad, j, problem(value) or f"bad value {value!r}"))
            else:
                parts[name].append(arr)
        codes = np.zeros(n_chunk, np.int64)  # agent_type codes of the chunk
        if header.has_agent_type:
            j = header.index[AGENT_TYPE]
            column = flat[j::n_fields]
            for raw in set(column) - agent_index.keys():
                agent_index[raw] = len(agent_index)
            codes = np.fromiter(map(agent_index.__getitem__, column), np.int64, len(column))
            agent_parts.append(codes)
            empty_type = [code for raw, code in agent_index.items() if not raw.strip()]
            if empty_type:
                hit = np.flatnonzero(np.isin(codes, empty_type))
                if len(hit):
                    faults.append((start + int(hit[0]), j, "empty agent_type"))
        if box:
            all_empty = np.zeros(n_chunk, bool)
            if blank:
                faults += _box_faults(header, flat, start, blank, codes, agent_index)
                all_empty = np.logical_and.reduce([blank.get(c, all_empty) for c in box])
            empty_parts.append(all_empty)
        if faults:
            row, j, reason = min(faults)
            raise TrackFileError(path, row + 2, reason, j + 1, header.names[j])

    n = len(body)
    cols = {c: np.concatenate(p) for c, p in parts.items()}
    box_empty = np.concatenate(empty_parts) if empty_parts else None
    if box_empty is not None and not box_empty.any():
        box_empty = None
    line = np.arange(2, n + 2, dtype=np.int64)
    # Range checks, all columns at once: the earliest offending line is reported.
    faults = []
    for name, v in cols.items():
        checks: list[tuple[np.ndarray, str]] = []
        if name in ID_COLUMNS:
            checks = [(v != np.trunc(v), "not an integer"), (v < 0, "negative")]
            checks.append((v > MAX_ID, f"larger than {MAX_ID}"))
        elif name == TIMESTAMP_MS:
            checks = [(np.abs(v) > MAX_ID, f"beyond +-{MAX_ID} ms")]
        elif name in ("length", "width"):
            not_positive = ~(v > 0) if box_empty is None else ~(v > 0) & ~box_empty
            checks = [(not_positive, "not > 0")]
        for mask, reason in checks:
            if mask.any():
                faults.append((int(np.argmax(mask)), header.index[name], reason))
    if faults:
        row, j, reason = min(faults)
        raw = next(csv.reader([body[row]]))[j].strip()
        raise TrackFileError(
            path, row + 2, f"{header.names[j]} {raw!r} is {reason}", j + 1, header.names[j]
        )
    ids = {name: cols[name].astype(np.int64) for name in ID_COLUMNS if name in cols}
    if agent_parts:
        agent_code = np.concatenate(agent_parts)
        agent_raw = tuple(sorted(agent_index, key=agent_index.__getitem__))
    else:
        agent_code = np.zeros(n, np.int64)
        agent_raw = ("",)
    prefix_names = tuple(sorted(prefix_index))
    rank = np.empty(len(prefix_index), np.int64)
    for p, code in prefix_index.items():
        rank[code] = prefix_names.index(p)
    value_names = ("x", "y", "vx", "vy") + box
    return _Rows(
        line=line,
        case=ids.get(CASE_ID),
        track=ids[TRACK_ID],
        prefix=rank[np.concatenate(prefix_parts)],
        prefixes=prefix_names,
        frame=ids[FRAME_ID],
        timestamp_ms=cols[TIMESTAMP_MS],
        agent_code=agent_code,
        agent_raw=agent_raw,
        values={c: cols[c] for c in value_names},
        box_empty=box_empty,
    )


def _box_faults(
    header: Header,
    flat: list[str],
    start: int,
    blank: dict[str, BoolArray],
    agent_codes: IntArray,
    agent_index: dict[str, int],
) -> list[tuple[int, int, str]]:
    """Faults of a chunk's empty box fields: allowed only all three together, on a
    row of a non-vehicle agent_type. (row, field index, reason), the first of each kind."""
    n_fields = len(header.names)
    n_chunk = len(flat) // n_fields
    none = np.zeros(n_chunk, bool)
    masks = {c: blank.get(c, none) for c in BOX_COLUMNS}
    any_empty = np.logical_or.reduce(list(masks.values()))
    all_empty = np.logical_and.reduce(list(masks.values()))
    faults = []
    partial = any_empty & ~all_empty
    if partial.any():
        r = int(np.argmax(partial))
        empty = [c for c in BOX_COLUMNS if masks[c][r]]
        given = [c for c in BOX_COLUMNS if not masks[c][r]]
        j = min(header.index[c] for c in empty)
        faults.append((
            start + r,
            j,
            f"empty {' and '.join(empty)} but {' and '.join(given)} given: "
            "psi_rad, length and width are all given or all empty",
        ))  # fmt: skip
    if header.has_agent_type:
        raw_of_code = sorted(agent_index, key=agent_index.__getitem__)
        is_vehicle = np.array([_agent_type_of(r).is_vehicle for r in raw_of_code])[agent_codes]
    else:
        is_vehicle = np.full(n_chunk, DEFAULT_VEHICLE_TYPE.is_vehicle)
    boxless_vehicle = all_empty & is_vehicle
    if boxless_vehicle.any():
        r = int(np.argmax(boxless_vehicle))
        if header.has_agent_type:
            kind = repr(flat[r * n_fields + header.index[AGENT_TYPE]].strip())
        else:
            kind = f"{DEFAULT_VEHICLE_TYPE.value!r} (the default: no agent_type column)"
        faults.append((
            start + r,
            min(header.index[c] for c in BOX_COLUMNS),
            f"empty psi_rad, length and width on a row of agent_type {kind}: only "
            "non-vehicle agents may leave the box empty",
        ))  # fmt: skip
    return faults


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


def _ms(value: float) -> str:
    """A millisecond value for a message: integral ones without exponent or decimals."""
    return str(int(value)) if float(value).is_integer() else f"{value:.3f}"


def _key_at(rows: _Rows, i: int) -> AgentKey:
    """The key of row i (file order)."""
    case = int(rows.case[i]) if rows.case is not None else None
    return AgentKey(case, int(rows.track[i]), rows.prefixes[rows.prefix[i]])


def _check_keys_and_time(path: Path, header: Header, rows: _Rows) -> IntArray:
    """Duplicate, box-consistency and timestamp checks; returns the (case, prefix,
    track, frame) sort order."""
    case = rows.case if rows.case is not None else np.zeros_like(rows.track)
    order = np.lexsort((rows.frame, rows.track, rows.prefix, case))
    c, p, t, f = case[order], rows.prefix[order], rows.track[order], rows.frame[order]
    same_key = (c[1:] == c[:-1]) & (p[1:] == p[:-1]) & (t[1:] == t[:-1])
    dup = np.flatnonzero(same_key & (f[1:] == f[:-1])) + 1
    if len(dup):
        k = dup[np.argmin(rows.line[order[dup]])]
        i, prev = order[k], order[k - 1]
        col, name = header.column(FRAME_ID)
        raise TrackFileError(
            path,
            int(rows.line[i]),
            f"duplicate row: track {_key_at(rows, i)} frame {f[k]} already on line "
            f"{rows.line[prev]}",
            col,
            name,
        )
    if rows.box_empty is not None:  # a track has its box on every row or on none
        starts = np.flatnonzero(np.r_[True, ~same_key])
        group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(order)]))
        empty = rows.box_empty[order]
        mixed = np.flatnonzero(empty != empty[starts][group])
        if len(mixed):
            k = mixed[np.argmin(rows.line[order[mixed]])]
            i, first = order[k], order[starts[group[k]]]
            given, blank = "psi_rad, length and width", "empty psi_rad, length and width"
            here, there = (given, blank) if empty[starts[group[k]]] else (blank, given)
            col = min(header.index[c] for c in BOX_COLUMNS) + 1
            raise TrackFileError(
                path,
                int(rows.line[i]),
                f"track {_key_at(rows, i)} has {here} here but {there} on line "
                f"{rows.line[first]} (its first frame): a track's box is on every row or on none",
                col,
                header.names[col - 1],
            )
    offset = timestamp_offset_ms(rows.frame, rows.timestamp_ms, case)
    expected = FRAME_PERIOD_MS * rows.frame + offset
    off = np.abs(rows.timestamp_ms - expected) > TIMESTAMP_TOLERANCE_MS
    if off.any():
        i = int(np.argmax(off))
        scope = f"case {case[i]}" if rows.case is not None else "the file"
        col, name = header.column(TIMESTAMP_MS)
        raise TrackFileError(
            path,
            int(rows.line[i]),
            f"timestamp {_ms(rows.timestamp_ms[i])} ms does not match frame_id {rows.frame[i]} "
            f"at 10 Hz: want {_ms(expected[i])} (= {FRAME_PERIOD_MS} * frame_id + offset "
            f"{_ms(offset[i])} ms of {scope})",
            col,
            name,
        )
    return order


def _agent_types(header: Header, raw: tuple[str, ...]) -> tuple[list[AgentType], list[bool]]:
    """AgentType per raw value, and whether it was a known INTERACTION value."""
    if not header.has_agent_type:
        default = DEFAULT_VEHICLE_TYPE if header.format.has_box else DEFAULT_PEDESTRIAN_TYPE
        return [default], [True]
    return [_agent_type_of(r) for r in raw], [r.strip().lower() in _KNOWN_TYPES for r in raw]


def _build(path: Path, header: Header, rows: _Rows, order: IntArray) -> tuple[Recording, list[str]]:
    warnings: list[str] = []
    case = rows.case[order] if rows.case is not None else None
    track = rows.track[order]
    prefix = rows.prefix[order]
    key_change = (track[1:] != track[:-1]) | (prefix[1:] != prefix[:-1])
    if case is not None:
        key_change |= case[1:] != case[:-1]
    starts = np.flatnonzero(np.r_[True, key_change])
    ends = np.r_[starts[1:], len(order)]
    lengths = ends - starts

    def frozen(a: np.ndarray) -> np.ndarray:
        a = np.ascontiguousarray(a)
        a.flags.writeable = False
        return a

    frame = frozen(rows.frame[order])
    stamp = frozen(np.rint(rows.timestamp_ms[order]).astype(np.int64))
    v = {k: a[order] for k, a in rows.values.items()}
    xy = frozen(np.stack([v["x"], v["y"]], axis=1))
    vel = frozen(np.stack([v["vx"], v["vy"]], axis=1))
    psi = frozen(v["psi_rad"]) if header.format.has_box else None
    # per row: whether its track has a box (every row of a track agrees, checked)
    boxed = np.full(len(order), header.format.has_box)
    if rows.box_empty is not None:
        boxed = ~rows.box_empty[order]

    group = np.repeat(np.arange(len(starts)), lengths)
    types, known = _agent_types(header, rows.agent_raw)
    code = rows.agent_code[order]
    if header.has_agent_type:
        unknown: dict[str, list[int]] = {}  # spelling (stripped, lower case) -> raw codes
        for raw_code in np.flatnonzero(~np.array(known)).tolist():
            unknown.setdefault(rows.agent_raw[raw_code].strip().lower(), []).append(raw_code)
        for spelling, raw_codes in sorted(unknown.items()):
            hit = np.isin(code, raw_codes)
            n_tracks = len(np.unique(group[hit]))
            warnings.append(
                f"{int(hit.sum())} rows ({n_tracks} tracks) have agent_type "
                f"{spelling!r}, not an INTERACTION type: read as 'other'"
            )
    else:
        warnings.append(
            f"no agent_type column: every track read as {types[0].value!r} "
            f"(the {header.format.value}-format default)"
        )
    all_types = list(AgentType)
    type_of = np.array([all_types.index(t) for t in types], dtype=np.int64)[code]
    changed_type = np.unique(group[type_of != type_of[starts][group]])
    if len(changed_type):
        warnings.append(
            f"{len(changed_type)} tracks change agent_type between rows (first: line "
            f"{rows.line[order[starts[changed_type[0]]]]}); each keeps its first frame's type"
        )
    if header.format.has_box:
        lw = np.stack([v["length"], v["width"]], axis=1)
        changed = np.any(lw != lw[starts][group], axis=1) & boxed
        changed_box = np.unique(group[changed])
        if len(changed_box):
            warnings.append(
                f"{len(changed_box)} tracks change length/width between rows (first: line "
                f"{rows.line[order[starts[changed_box[0]]]]}); each keeps its first frame's box"
            )
    tracks = []
    for a, b in zip(starts.tolist(), ends.tolist()):
        box = psi is not None and bool(boxed[a])
        tracks.append(
            Track(
                key=AgentKey(
                    int(case[a]) if case is not None else None,
                    int(track[a]),
                    rows.prefixes[prefix[a]],
                ),
                agent_type=types[code[a]],
                frame_ids=frame[a:b],
                timestamp_ms=stamp[a:b],
                xy_m=xy[a:b],
                velocity_mps=vel[a:b],
                heading_rad=psi[a:b] if box else None,  # type: ignore[index]
                length_m=float(v["length"][a]) if box else None,
                width_m=float(v["width"][a]) if box else None,
            )
        )
    recording = Recording(
        source=str(path),
        format=header.format,
        tracks=tuple(tracks),
        extra_columns=header.extra_columns,
        defaulted_agent_type=not header.has_agent_type,
    )
    return recording, warnings


def _split(path: Path, text: str) -> tuple[Header, list[str]]:
    lines = text.split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise TrackFileError(path, 1, "empty file")
    header = parse_header(lines[0], path)
    if len(lines) == 1:
        raise TrackFileError(path, 2, "no data rows after the header")
    return header, lines[1:]


def read_recording_with_warnings(path: str | os.PathLike[str]) -> tuple[Recording, tuple[str, ...]]:
    """Read a track file; also return what was accepted but worth knowing (unknown
    agent types, defaulted agent types, boxes or types changing within a track).
    Raises TrackFileError for a malformed file, OSError if it cannot be read."""
    path = Path(path)
    text = _decode(path, path.read_bytes())
    header, body = _split(path, text)
    body_start = text.find("\n") + 1  # scans below skip the header without copying the text
    strict_chars = text.find("_", body_start) >= 0 or not text.isascii()
    quoted = text.find('"', body_start) >= 0
    rows = _parse_rows(path, header, body, quoted=quoted, strict_chars=strict_chars)
    order = _check_keys_and_time(path, header, rows)
    recording, warnings = _build(path, header, rows, order)
    return recording, tuple(warnings)


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a track file (see the module docstring for what is accepted); warnings are logged."""
    recording, warnings = read_recording_with_warnings(path)
    for w in warnings:
        log.warning("%s: %s", path, w)
    return recording


# ---------------------------------------------------------------------------- writing


def _check_writable(recording: Recording) -> list[Track]:
    """Tracks in file order, after the checks that keep the writer from producing
    a file the reader would reject."""
    fmt = recording.format
    if not recording.tracks:
        raise ValueError(
            "write_recording: no tracks (a file with a header only is not a track file)"
        )
    tracks = sorted(recording.tracks, key=lambda t: t.key.sort_key)
    seen: set[AgentKey] = set()
    for t in tracks:
        where = f"write_recording: track {t.key}"
        if t.key in seen:
            raise ValueError(f"{where}: duplicate key")
        seen.add(t.key)
        if (t.key.case_id is not None) != fmt.has_case:
            raise ValueError(
                f"{where}: case_id must be {'set' if fmt.has_case else 'None'} for {fmt.value}"
            )
        if min(t.key.track_id, t.key.case_id or 0, int(t.frame_ids[0])) < 0:
            raise ValueError(f"{where}: ids and frame ids must be >= 0")
        if not (
            np.issubdtype(t.frame_ids.dtype, np.integer)
            and np.issubdtype(t.timestamp_ms.dtype, np.integer)
        ):
            raise ValueError(f"{where}: frame_ids and timestamp_ms must be integer arrays")
        boxed = (t.heading_rad is not None, t.length_m is not None, t.width_m is not None)
        boxless_ok = not any(boxed) and not t.agent_type.is_vehicle  # written as empty fields
        if fmt.has_box and not all(boxed) and not boxless_ok:
            raise ValueError(
                f"{where}: a {fmt.value} file needs heading_rad, length_m and width_m "
                "(a non-vehicle track may have none of the three)"
            )
        if not fmt.has_box and any(boxed):
            raise ValueError(
                f"{where}: a {fmt.value} file has no heading or box; they would be lost"
            )
        # Track checks these when it is made; its arrays may have been changed since.
        arrays = [t.xy_m, t.velocity_mps] + ([t.heading_rad] if t.heading_rad is not None else [])
        if not all(np.isfinite(a).all() for a in arrays):
            raise ValueError(f"{where}: non-finite position, velocity or heading")
    frames = np.concatenate([t.frame_ids for t in tracks])
    stamps = np.concatenate([t.timestamp_ms for t in tracks]).astype(np.float64)
    case = np.concatenate([np.full(len(t), t.key.case_id or 0) for t in tracks])
    offset = timestamp_offset_ms(frames, stamps, case)
    bad = np.abs(stamps - FRAME_PERIOD_MS * frames - offset) > TIMESTAMP_TOLERANCE_MS
    if bad.any():
        owner = np.repeat(np.arange(len(tracks)), [len(t) for t in tracks])[int(np.argmax(bad))]
        raise ValueError(
            f"write_recording: track {tracks[owner].key}: timestamps disagree with frame ids "
            "at 10 Hz"
        )
    return tracks


def iter_csv_chunks(recording: Recording, chunk_rows: int = _CHUNK_ROWS) -> Iterator[str]:
    """The file `write_recording` writes, as consecutive pieces of text (header first).
    Raises ValueError for a recording the format cannot represent."""
    fmt = recording.format
    tracks = _check_writable(recording)
    names = columns_of(fmt)
    yield ",".join(names) + "\n"
    row_format = ",".join(_FIELD_FORMATS.get(n, f"%.{XY_DECIMALS}f") for n in names)
    counts = [len(t) for t in tracks]

    def per_row(values: Sequence[Any]) -> np.ndarray:
        return np.repeat(np.array(values, dtype=object), counts)

    xy = np.concatenate([t.xy_m for t in tracks])
    vel = np.concatenate([t.velocity_mps for t in tracks])
    columns: dict[str, np.ndarray] = {
        CASE_ID: per_row([t.key.case_id for t in tracks]),
        TRACK_ID: per_row([f"{t.key.prefix}{int(t.key.track_id)}" for t in tracks]),
        FRAME_ID: np.concatenate([t.frame_ids for t in tracks]),
        TIMESTAMP_MS: np.concatenate([t.timestamp_ms for t in tracks]),
        AGENT_TYPE: per_row([t.agent_type.value for t in tracks]),
        "x": xy[:, 0],
        "y": xy[:, 1],
        "vx": vel[:, 0],
        "vy": vel[:, 1],
    }
    boxless = np.zeros(len(xy), bool)  # rows written with empty psi_rad, length, width
    if fmt.has_box:
        boxless = per_row([t.length_m is None for t in tracks]).astype(bool)
        nan = [np.full(len(t), np.nan) for t in tracks]
        columns["psi_rad"] = np.concatenate(
            [t.heading_rad if t.heading_rad is not None else e for t, e in zip(tracks, nan)]
        )
        sizes = [(t.length_m, t.width_m) if t.length_m is not None else (0, 0) for t in tracks]
        columns["length"] = per_row([s[0] for s in sizes]).astype(np.float64)
        columns["width"] = per_row([s[1] for s in sizes]).astype(np.float64)
    box_at = [names.index(c) for c in BOX_COLUMNS if c in names]
    blank_format = ",".join(
        "%s" if n in BOX_COLUMNS else _FIELD_FORMATS.get(n, f"%.{XY_DECIMALS}f") for n in names
    )
    n = len(xy)
    for a in range(0, n, chunk_rows):
        b = min(a + chunk_rows, n)
        pieces = [columns[name][a:b].tolist() for name in names]
        if not boxless[a:b].any():
            yield "\n".join(row_format % row for row in zip(*pieces)) + "\n"
            continue
        if boxless[a:b].all():
            for k in box_at:
                pieces[k] = [""] * (b - a)
            yield "\n".join(blank_format % row for row in zip(*pieces)) + "\n"
            continue
        blank = boxless[a:b].tolist()
        for k in box_at:
            pieces[k] = ["" if e else x for x, e in zip(pieces[k], blank)]
        rows = zip(zip(*pieces), blank)
        yield "\n".join((blank_format if e else row_format) % row for row, e in rows) + "\n"


def _atomic_write_chunks(path: Path, chunks: Iterable[str]) -> None:
    """Stream text to a temporary file beside `path`, then rename it into place, so
    that a partial file never stands under the final name. The temporary file is
    created by open() (mode 0o666 less the umask, like any file the user writes;
    mkstemp would leave it 0o600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.part")
    try:
        with open(tmp, "x", encoding="utf-8", newline="") as fh:
            for chunk in chunks:
                fh.write(chunk)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_recording(recording: Recording, path: str | os.PathLike[str]) -> None:
    """Write a recording as an INTERACTION file of its format (module docstring),
    atomically. Raises ValueError, leaving any existing file untouched, for a
    recording the reader would reject (duplicate keys, missing boxes, NaN, ...)."""
    _atomic_write_chunks(Path(path), iter_csv_chunks(recording))


def format_recording(recording: Recording) -> str:
    """The exact text `write_recording` writes."""
    return "".join(iter_csv_chunks(recording))


# ---------------------------------------------------------------------------- inspecting


def summarise(recording: Recording) -> dict[str, Any]:
    """Counts for `data inspect`: cases (None outside challenge files), tracks, rows,
    agent_types {value: tracks}, frames (distinct frame ids, summed over cases),
    duration_s (first to last timestamp, summed over cases), samples (windows
    `replay.samples.count_windows` cuts)."""
    from replay.samples import count_windows

    agent_types: dict[str, int] = {}
    for t in recording.tracks:
        agent_types[t.agent_type.value] = agent_types.get(t.agent_type.value, 0) + 1
    frames = 0
    duration_ms = 0
    for case_id in recording.case_ids:
        tracks = recording.tracks_of_case(case_id)
        frames += len(np.unique(np.concatenate([t.frame_ids for t in tracks])))
        duration_ms += max(int(t.timestamp_ms[-1]) for t in tracks) - min(
            int(t.timestamp_ms[0]) for t in tracks
        )
    return {
        "cases": len(recording.case_ids) if recording.format.has_case else None,
        "tracks": len(recording.tracks),
        "rows": sum(len(t) for t in recording.tracks),
        "agent_types": dict(sorted(agent_types.items())),
        "frames": frames,
        "duration_s": round(duration_ms / 1000.0, 3),
        "samples": count_windows(recording),
    }


def inspect_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What `data inspect` prints for one file. Never raises for a bad or unreadable
    file: the reason goes into "errors" and the counts are None (format too, unless
    the header could be read)."""
    out: dict[str, Any] = {
        "file": str(path),
        "format": None,
        "cases": None,
        "tracks": None,
        "rows": None,
        "agent_types": None,
        "frames": None,
        "duration_s": None,
        "samples": None,
        "extra_columns": [],
        "defaulted_agent_type": None,
        "warnings": [],
        "errors": [],
    }
    try:
        recording, warnings = read_recording_with_warnings(path)
    except TrackFileError as exc:
        out["errors"].append(str(exc))
        try:  # the header may still tell the format
            with open(path, encoding="utf-8-sig", newline="") as fh:
                header = parse_header(fh.readline().rstrip("\r\n"), path)
            out["format"] = header.format.value
            out["extra_columns"] = list(header.extra_columns)
            out["defaulted_agent_type"] = not header.has_agent_type
        except (TrackFileError, OSError, UnicodeDecodeError):
            pass
        return out
    except OSError as exc:
        out["errors"].append(f"{path}: {exc.strerror or exc}")
        return out
    out.update(summarise(recording))
    out["format"] = recording.format.value
    out["extra_columns"] = list(recording.extra_columns)
    out["defaulted_agent_type"] = recording.defaulted_agent_type
    out["warnings"] = list(warnings)
    return out
