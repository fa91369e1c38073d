"""Reading INTERACTION track files (replay/interaction/format.py for the format).

Everything a raw file can vary in is normalised here, once; downstream code sees
`Recording` / `Track` only, never a CSV column name.

- Extra columns are accepted, left unread and named in `Recording.extra_columns`.
- A file without `agent_type`: every track is read as its format's default type
  and `Recording.defaulted_agent_type` is True.
- agent_type values that are not INTERACTION types are read as `other`, counted,
  and reported as warnings (`read_recording_with_warnings`, `inspect_file`).
- Tolerated: a UTF-8 BOM, CRLF (or CR) line endings, whitespace around fields and
  names, upper-case column names and agent types, trailing empty lines, ids
  written as floats (`1.0`, as the prediction-challenge files do), rows in any
  order, quoted fields.
- Track ids written with a letter prefix (`P1`, `P12`) are accepted in any file
  (`P12` and `12` are different tracks).
- Vehicle-format rows of a non-vehicle agent_type (pedestrian/bicycle, ..., other)
  may leave psi_rad, length and width all three empty: that track has
  heading_rad, length_m and width_m None.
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
Nothing is returned unless every row passed: the file is parsed completely
(replay/interaction/parse.py: checks 1 to 4), then built.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from replay.arrays import IntArray
from replay.interaction.format import (
    BOX_COLUMNS,
    DEFAULT_PEDESTRIAN_TYPE,
    DEFAULT_VEHICLE_TYPE,
    FRAME_ID,
    KNOWN_TYPES,
    TIMESTAMP_MS,
    TIMESTAMP_TOLERANCE_MS,
    Header,
    TrackFileError,
    agent_type_of,
    parse_header,
    timestamp_offset_ms,
)
from replay.interaction.parse import Rows, read_rows
from replay.types import FRAME_PERIOD_MS, AgentKey, AgentType, Recording, Track

log = logging.getLogger(__name__)


def _ms(value: float) -> str:
    """A millisecond value for a message: integral ones without exponent or decimals."""
    return str(int(value)) if float(value).is_integer() else f"{value:.3f}"


def _key_at(rows: Rows, i: int) -> AgentKey:
    """The key of row i (file order)."""
    case = int(rows.case[i]) if rows.case is not None else None
    return AgentKey(case, int(rows.track[i]), rows.prefixes[rows.prefix[i]])


def _check_keys_and_time(path: Path, header: Header, rows: Rows) -> IntArray:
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
    return [agent_type_of(r) for r in raw], [r.strip().lower() in KNOWN_TYPES for r in raw]


def _build(path: Path, header: Header, rows: Rows, order: IntArray) -> tuple[Recording, list[str]]:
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


def read_recording_with_warnings(path: str | os.PathLike[str]) -> tuple[Recording, tuple[str, ...]]:
    """Read a track file; also return what was accepted but worth knowing (unknown
    agent types, defaulted agent types, boxes or types changing within a track).
    Raises TrackFileError for a malformed file, OSError if it cannot be read."""
    path = Path(path)
    header, rows = read_rows(path)
    order = _check_keys_and_time(path, header, rows)
    recording, warnings = _build(path, header, rows, order)
    return recording, tuple(warnings)


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a track file (see the module docstring for what is accepted); warnings are logged."""
    recording, warnings = read_recording_with_warnings(path)
    for w in warnings:
        log.warning("%s: %s", path, w)
    return recording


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
