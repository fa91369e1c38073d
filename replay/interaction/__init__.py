"""INTERACTION track files: the one adapter between their CSV columns and our types.

format.py says what the files hold (variants, columns, the 10 Hz rule); reader.py
what is accepted and rejected, with which message (parse.py does checks 1 to 4 on
pyarrow's CSV reader); writer.py how files are written.
"""

from replay.interaction.format import (
    Header,
    TrackFileError,
    columns_of,
    format_of,
    parse_header,
    timestamp_offset_ms,
)
from replay.interaction.reader import (
    inspect_file,
    read_recording,
    read_recording_with_warnings,
    summarise,
)
from replay.interaction.writer import format_recording, iter_csv_chunks, write_recording

__all__ = [
    "Header",
    "TrackFileError",
    "columns_of",
    "format_of",
    "format_recording",
    "inspect_file",
    "iter_csv_chunks",
    "parse_header",
    "read_recording",
    "read_recording_with_warnings",
    "summarise",
    "timestamp_offset_ms",
    "write_recording",
]
