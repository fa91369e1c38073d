"""Writing INTERACTION track files (replay/interaction/format.py for the format).

The writer emits the dataset's own column order for the recording's format, rows
sorted by (case_id,) track id prefix, track_id, frame_id, with fixed formatting
(x, y, vx, vy, psi_rad to 3 decimals, i.e. millimetres and milliradians; length,
width to 2; ids and timestamps as integers, a track id after its prefix; empty
psi_rad, length, width for a track without a box; `\\n` line ends), so the bytes
are a pure function of the data (of the float values: as with printf, a value that
rounds to zero from below is written `-0.000`, so a file that has such fields keeps
them through a read and a write). Extra columns are not written; a file read
without agent_type is written with it.

A recording the reader would reject (duplicate keys, missing boxes, NaN,
timestamps off 10 Hz, ...) raises ValueError. The file is written atomically
(replay.files.atomic_write_text): an existing file is replaced whole, or left
untouched when anything fails.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any, Final

import numpy as np

from replay.files import atomic_write_text
from replay.interaction.format import (
    AGENT_TYPE,
    BOX_COLUMNS,
    BOX_DECIMALS,
    CASE_ID,
    FRAME_ID,
    TIMESTAMP_MS,
    TIMESTAMP_TOLERANCE_MS,
    TRACK_ID,
    XY_DECIMALS,
    columns_of,
    timestamp_offset_ms,
)
from replay.types import FRAME_PERIOD_MS, AgentKey, Recording, Track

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
    """The file `write_recording` writes, as consecutive pieces of text (header
    first, then up to `chunk_rows` rows per piece). Raises ValueError for a
    recording the format cannot represent."""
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


def write_recording(recording: Recording, path: str | os.PathLike[str]) -> None:
    """Write a recording as an INTERACTION file of its format (module docstring),
    atomically. Raises ValueError, leaving any existing file untouched, for a
    recording the reader would reject (duplicate keys, missing boxes, NaN, ...)."""
    atomic_write_text(os.fspath(path), iter_csv_chunks(recording))


def format_recording(recording: Recording) -> str:
    """The exact text `write_recording` writes."""
    return "".join(iter_csv_chunks(recording))
