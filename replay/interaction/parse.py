"""A track file's bytes to checked columns: structure, values and ranges (checks 1
to 4 of replay/interaction/reader.py, whose docstring states the rules).

pyarrow's CSV reader splits the fields, every column read as text; pyarrow.compute
and numpy check and convert them. The exact rules are written once, in Python
(`_value_problem`, `_track_id_problem`, `_check_field_counts`, Python's csv module
for quoted files): the vectorised path accepts only what they accept, and hands
them the few fields it does not take itself, to accept them or to word the fault.
"""

from __future__ import annotations

import csv
import gc
import math
import operator
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from replay.arrays import BoolArray, FloatArray, IntArray
from replay.interaction.format import (
    AGENT_TYPE,
    BOX_COLUMNS,
    CASE_ID,
    DEFAULT_VEHICLE_TYPE,
    FRAME_ID,
    ID_COLUMNS,
    MAX_ID,
    TIMESTAMP_MS,
    TRACK_ID,
    Header,
    TrackFileError,
    agent_type_of,
    parse_header,
)

_BOM: Final = b"\xef\xbb\xbf"
# The characters str.strip() removes that can stand inside a line of ASCII text.
_SPACES: Final = " \t\x0b\x0c\x1c\x1d\x1e\x1f"
# What float() takes, less nan/inf (and underscores, which we refuse): pyarrow's
# cast to float64 takes all of these and gives the same value.
_DECIMAL: Final = r"^[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?$"
# INTERACTION pedestrian/bicycle files write track ids with a letter prefix (`P1`,
# `P12`; the dataset's python/utils/dataset_reader.py keeps them as strings). Ours:
# ASCII letters then ASCII digits, accepted in the track_id column of any file.
_PREFIXED_ID: Final = re.compile(r"\s*([A-Za-z]+)([0-9]+)\s*")
_PREFIXED_TRIMMED: Final = r"^(?P<prefix>[A-Za-z]+)(?P<number>[0-9]+)$"  # its RE2 twin
_LETTER: Final = re.compile(r"[A-Za-z]")


@dataclass(frozen=True)
class Rows:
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


@dataclass
class _Column:
    """One numeric column converted: (N,) values (NaN where a box field is empty),
    where box fields are empty, track id prefixes (codes into `prefixes`, unsorted),
    and the first field that is not a value, if any: (row, reason)."""

    values: FloatArray
    blank: BoolArray | None = None  # box columns only
    prefix_code: IntArray | None = None  # track_id only
    prefixes: list[str] = field(default_factory=list)
    fault: tuple[int, str] | None = None


def _value_problem(text: str) -> str | None:
    """Why a field is not a plain finite decimal number, or None if it is."""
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


def _check_utf8(path: Path, data: bytes) -> None:
    try:
        data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line_start = data.rfind(b"\n", 0, exc.start) + 1
        line = data.count(b"\n", 0, exc.start) + 1
        column = data.count(b",", line_start, exc.start) + 1
        raise TrackFileError(path, line, f"not UTF-8 text (byte {exc.start})", column) from None


def _content_end(data: bytes) -> int:
    """Where the trailing blank lines (str.isspace only) of UTF-8 `data` begin."""
    end = len(data)
    while end > 0:
        start = data.rfind(b"\n", 0, end) + 1
        if data[start:end].decode().strip():
            return end
        end = max(start - 1, 0)
    return 0


def _check_field_counts(path: Path, counts: IntArray, lines: list[str], n_fields: int) -> None:
    wrong = np.flatnonzero(counts != n_fields)
    if len(wrong):
        i = int(wrong[0])
        if not lines[i].strip():
            raise TrackFileError(path, i + 2, "empty line between rows")
        raise TrackFileError(path, i + 2, f"{counts[i]} fields, the header has {n_fields}")


def _check_commas(path: Path, lines: list[str], n_fields: int) -> None:
    """The field counts of an unquoted body, exactly."""
    count = operator.methodcaller("count", ",")
    counts = np.fromiter(map(count, lines), np.int64, len(lines)) + 1
    _check_field_counts(path, counts, lines, n_fields)


def _csv_rows(path: Path, lines: list[str], n_fields: int) -> list[list[str]]:
    """The rows of a body with quoted fields, by Python's csv module (strict)."""
    rows: list[list[str]] = []
    reader = csv.reader(lines, strict=True)
    was_enabled = gc.isenabled()
    gc.disable()  # a million small lists would trigger collection after collection
    try:
        while True:
            try:
                row = next(reader)
            except StopIteration:
                break
            except csv.Error as exc:
                raise TrackFileError(path, reader.line_num + 1, f"unreadable row: {exc}") from None
            if reader.line_num != len(rows) + 1:
                raise TrackFileError(path, len(rows) + 2, "quoted field spans lines")
            rows.append(row)
    finally:
        if was_enabled:
            gc.enable()
    _check_field_counts(path, np.fromiter(map(len, rows), np.int64, len(rows)), lines, n_fields)
    return rows


def _arrow_table(body: pa.Buffer, n_fields: int, include: list[int]) -> pa.Table | None:
    """The body's fields (no quotes in it) as string columns named by field index;
    None where a row's field count is not n_fields or pyarrow cannot split the
    text (a row longer than its block)."""
    try:
        return pacsv.read_csv(
            body,
            read_options=pacsv.ReadOptions(column_names=[str(i) for i in range(n_fields)]),
            parse_options=pacsv.ParseOptions(
                quote_char=False,
                escape_char=False,
                newlines_in_values=False,
                ignore_empty_lines=False,  # an empty line reads as a row of empty fields
                invalid_row_handler=lambda row: "error",
            ),
            convert_options=pacsv.ConvertOptions(
                column_types={str(j): pa.string() for j in include},
                include_columns=[str(j) for j in include],
                strings_can_be_null=False,
                check_utf8=False,  # checked before
            ),
        )
    except pa.ArrowInvalid:
        return None


def _column(name: str, text: pa.ChunkedArray) -> _Column:
    """A numeric column's (N,) text converted: by one cast where every field is a
    plain decimal; else by pattern (box fields may be empty, track ids prefixed),
    and the fields no pattern takes by the exact rules."""
    try:
        values = pc.cast(text, pa.float64()).to_numpy()
        if np.isfinite(values).all():
            return _Column(values)
    except pa.ArrowInvalid:
        pass
    trimmed = pc.utf8_trim(text, _SPACES)
    plain = pc.match_substring_regex(trimmed, _DECIMAL)
    column = _Column(np.full(len(text), np.nan))
    ok = plain.to_numpy(zero_copy_only=False)
    column.values[ok] = pc.cast(pc.filter(trimmed, plain), pa.float64()).to_numpy()
    ok &= np.isfinite(column.values)  # `1e999`: left to the exact rules
    if name in BOX_COLUMNS:
        column.blank = pc.equal(pc.binary_length(trimmed), 0).to_numpy(zero_copy_only=False)
        ok |= column.blank
    if name == TRACK_ID:
        ok |= _split_prefixes(trimmed, column)
    _convert_exactly(name, text, np.flatnonzero(~ok), column)
    return column


def _split_prefixes(trimmed: pa.ChunkedArray, column: _Column) -> BoolArray:
    """Fill in the number and prefix of every `P12`-style track id (spaces already
    trimmed); (N,) where there was one."""
    parts = pc.extract_regex(trimmed, _PREFIXED_TRIMMED)
    valid = parts.is_valid()
    matched = valid.to_numpy(zero_copy_only=False)
    numbers = pc.filter(pc.struct_field(parts, "number"), valid)
    column.values[matched] = pc.cast(numbers, pa.float64()).to_numpy()
    prefix = pc.if_else(valid, pc.struct_field(parts, "prefix"), "")
    encoded = pc.dictionary_encode(prefix).combine_chunks()
    column.prefix_code = encoded.indices.to_numpy().astype(np.int64)
    column.prefixes = encoded.dictionary.to_pylist()
    return matched


def _convert_exactly(name: str, text: pa.ChunkedArray, rows: IntArray, column: _Column) -> None:
    """Convert the fields at `rows` (ascending) into `column` by the exact rules,
    up to the first that is not a value: that one becomes `column.fault`."""
    problem = _track_id_problem if name == TRACK_ID else _value_problem
    codes = column.prefix_code
    for i, raw in zip(rows.tolist(), pc.take(text, rows).to_pylist()):
        if column.blank is not None and not raw.strip():
            column.blank[i] = True
            continue
        reason = problem(raw)
        if reason is not None:
            column.fault = (i, reason)
            return
        if codes is not None and (m := _PREFIXED_ID.fullmatch(raw)):  # a track id like P12
            if m[1] not in column.prefixes:
                column.prefixes.append(m[1])
            codes[i] = column.prefixes.index(m[1])
            column.values[i] = float(m[2])
        else:
            column.values[i] = float(raw)


def _box_faults(
    header: Header, blank: dict[str, BoolArray], agent_code: IntArray, agent_raw: tuple[str, ...]
) -> list[tuple[int, int, str]]:
    """Faults of empty box fields (`blank`: (N,) per box column): allowed only all
    three together, on a row of a non-vehicle agent_type. (row, field index,
    reason), the first of each kind."""
    any_empty = np.logical_or.reduce([blank[c] for c in BOX_COLUMNS])
    all_empty = np.logical_and.reduce([blank[c] for c in BOX_COLUMNS])
    faults = []
    partial = any_empty & ~all_empty
    if partial.any():
        r = int(np.argmax(partial))
        empty = [c for c in BOX_COLUMNS if blank[c][r]]
        given = [c for c in BOX_COLUMNS if not blank[c][r]]
        faults.append((
            r,
            min(header.index[c] for c in empty),
            f"empty {' and '.join(empty)} but {' and '.join(given)} given: "
            "psi_rad, length and width are all given or all empty",
        ))  # fmt: skip
    if header.has_agent_type:
        is_vehicle = np.array([agent_type_of(r).is_vehicle for r in agent_raw])[agent_code]
    else:
        is_vehicle = np.full(len(agent_code), DEFAULT_VEHICLE_TYPE.is_vehicle)
    boxless_vehicle = all_empty & is_vehicle
    if boxless_vehicle.any():
        r = int(np.argmax(boxless_vehicle))
        if header.has_agent_type:
            kind = repr(agent_raw[agent_code[r]].strip())
        else:
            kind = f"{DEFAULT_VEHICLE_TYPE.value!r} (the default: no agent_type column)"
        faults.append((
            r,
            min(header.index[c] for c in BOX_COLUMNS),
            f"empty psi_rad, length and width on a row of agent_type {kind}: only "
            "non-vehicle agents may leave the box empty",
        ))  # fmt: skip
    return faults


def _range_fault(
    header: Header, cols: dict[str, FloatArray], box_empty: BoolArray | None
) -> tuple[int, int, str] | None:
    """The earliest (row, field index, reason) of a value out of its range, if any."""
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
    return min(faults) if faults else None


def _split(path: Path) -> tuple[Header, bytes, int, int]:
    """Check 1 (text and header): the header, and the text with the body (the data
    lines, trailing blank lines cut) at [start, end)."""
    data = path.read_bytes()
    if not data.isascii():
        _check_utf8(path, data)
        data = data.removeprefix(_BOM)
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    end = _content_end(data)
    if end == 0:
        raise TrackFileError(path, 1, "empty file")
    newline = data.find(b"\n", 0, end)
    header = parse_header(data[: newline if newline >= 0 else end].decode(), path)
    if newline < 0:
        raise TrackFileError(path, 2, "no data rows after the header")
    return header, data, newline + 1, end


def _fields(
    path: Path, header: Header, data: bytes, start: int, end: int
) -> tuple[dict[str, pa.ChunkedArray], bool]:
    """Check 2 (structure): every known column's (N,) fields as text; and whether
    pyarrow split them (it reads an empty line as a row of empty fields, which
    the value checks then find)."""
    n_fields = len(header.names)
    quoted = data.find(b'"', start, end) >= 0
    if not quoted:
        include = sorted(header.index.values())
        table = _arrow_table(pa.py_buffer(data)[start:end], n_fields, include)
        if table is not None:
            return {c: table.column(str(j)) for c, j in header.index.items()}, True
    lines = data[start:end].decode().split("\n")
    if quoted:
        rows = _csv_rows(path, lines, n_fields)
    else:  # a field count pyarrow refused, or a row it could not split
        _check_commas(path, lines, n_fields)
        rows = [line.split(",") for line in lines]
    columns = {c: pa.array([r[j] for r in rows], pa.string()) for c, j in header.index.items()}
    return {c: pa.chunked_array([a]) for c, a in columns.items()}, False


def _value_faults(
    header: Header, columns: dict[str, _Column], agent_code: IntArray, agent_raw: tuple[str, ...]
) -> tuple[list[tuple[int, int, str]], BoolArray | None]:
    """Check 3 (values): the first fault of each column and kind, (row, field
    index, reason); and (N,) whether a row's box fields are all empty (None: no
    such row)."""
    faults = [(col.fault[0], header.index[c], col.fault[1])
              for c, col in columns.items() if col.fault is not None]  # fmt: skip
    if header.has_agent_type:
        empty_type = [k for k, raw in enumerate(agent_raw) if not raw.strip()]
        hit = np.flatnonzero(np.isin(agent_code, empty_type))
        if len(hit):
            faults.append((int(hit[0]), header.index[AGENT_TYPE], "empty agent_type"))
    blank = {c: columns[c].blank for c in BOX_COLUMNS if c in columns}
    if all(b is None for b in blank.values()):
        return faults, None
    none = np.zeros(len(agent_code), bool)
    filled: dict[str, BoolArray] = {c: b if b is not None else none for c, b in blank.items()}
    faults += _box_faults(header, filled, agent_code, agent_raw)
    box_empty = np.logical_and.reduce(list(filled.values()))
    return faults, box_empty if box_empty.any() else None


def read_rows(path: Path) -> tuple[Header, Rows]:
    """Every row of a track file, after checks 1 to 4 (text and header, structure,
    values, ranges). Raises TrackFileError, OSError if the file cannot be read."""
    header, data, start, end = _split(path)
    text, by_arrow = _fields(path, header, data, start, end)
    n = len(text[TRACK_ID])
    numeric = [c for c in header.index if c != AGENT_TYPE]
    with ThreadPoolExecutor() as pool:  # pyarrow.compute runs without the GIL
        columns = dict(zip(numeric, pool.map(_column, numeric, [text[c] for c in numeric])))
    agent_raw: tuple[str, ...] = ("",)
    agent_code = np.zeros(n, np.int64)
    if header.has_agent_type:
        encoded = pc.dictionary_encode(text[AGENT_TYPE]).combine_chunks()
        agent_raw = tuple(encoded.dictionary.to_pylist())
        agent_code = encoded.indices.to_numpy().astype(np.int64)
    faults, box_empty = _value_faults(header, columns, agent_code, agent_raw)
    if faults:
        if by_arrow:  # an empty line, not its empty fields, is the fault to report
            _check_commas(path, data[start:end].decode().split("\n"), len(header.names))
        row, j, reason = min(faults)
        raise TrackFileError(path, row + 2, reason, j + 1, header.names[j])
    cols = {c: col.values for c, col in columns.items()}
    fault = _range_fault(header, cols, box_empty)
    if fault is not None:
        row, j, reason = fault
        name = header.names[j]
        raw = text[name][row].as_py().strip()
        raise TrackFileError(path, row + 2, f"{name} {raw!r} is {reason}", j + 1, name)
    ids = {name: cols[name].astype(np.int64) for name in ID_COLUMNS if name in cols}
    track = columns[TRACK_ID]
    prefixes = tuple(sorted(track.prefixes or [""]))
    rank = np.array([prefixes.index(p) for p in track.prefixes or [""]], np.int64)
    code = track.prefix_code if track.prefix_code is not None else np.zeros(n, np.int64)
    box = BOX_COLUMNS if header.format.has_box else ()
    return header, Rows(
        line=np.arange(2, n + 2, dtype=np.int64),
        case=ids.get(CASE_ID),
        track=ids[TRACK_ID],
        prefix=rank[code],
        prefixes=prefixes,
        frame=ids[FRAME_ID],
        timestamp_ms=cols[TIMESTAMP_MS],
        agent_code=agent_code,
        agent_raw=agent_raw,
        values={c: cols[c] for c in ("x", "y", "vx", "vy") + box},
        box_empty=box_empty,
    )
