"""Reading INTERACTION track files: `replay.interaction.read_recording` on a
synthetic vehicle-format file, measured in one run on this machine.

The file is written by `write_recording` (so it is canonical: the reader's
common path) into a temporary folder from a seeded recording: tracks of 500
frames at 10 Hz, random-walk positions on the file's millimetre grid, cars and
every seventh track a truck.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from statistics import median

import numpy as np

from replay.interaction import read_recording, write_recording
from replay.types import AgentKey, AgentType, Recording, Track, TrackFormat


def synthetic_recording(rows: int, frames_per_track: int = 500, seed: int = 0) -> Recording:
    """A vehicle-format recording of `rows` rows in all (tracks of frames_per_track
    frames, the last one shorter)."""
    rng = np.random.default_rng(seed)
    tracks = []
    for k in range(-(-rows // frames_per_track)):
        n = min(frames_per_track, rows - k * frames_per_track)
        frames = np.arange(n, dtype=np.int64) + int(rng.integers(1, 1000))
        xy_m = np.cumsum(rng.normal(0.0, 0.5, (n, 2)), axis=0) + rng.uniform(900.0, 1100.0, 2)
        tracks.append(
            Track(
                key=AgentKey(None, k + 1),
                agent_type=AgentType.TRUCK if k % 7 == 0 else AgentType.CAR,
                frame_ids=frames,
                timestamp_ms=frames * 100,
                xy_m=np.round(xy_m, 3),
                velocity_mps=np.round(rng.normal(0.0, 5.0, (n, 2)), 3),
                heading_rad=np.round(rng.uniform(-np.pi, np.pi, n), 3),
                length_m=round(float(rng.uniform(4.0, 6.0)), 2),
                width_m=round(float(rng.uniform(1.7, 2.2)), 2),
            )
        )
    return Recording("synthetic", TrackFormat.VEHICLE, tuple(tracks))


def bench_read_interaction(rows: int = 1_000_000, repeats: int = 3) -> dict[str, float]:
    """Seconds (and sizes) measured in one run:

    rows            data rows in the file
    file_mb         its size, MB (10**6 bytes)
    write_s         write_recording of the synthetic recording
    read_best_s     read_recording, fastest of `repeats` reads
    read_median_s   read_recording, median of `repeats` reads

    Raises RuntimeError if what is read back differs from what was written.
    """
    recording = synthetic_recording(rows)
    with tempfile.TemporaryDirectory(prefix="bench-interaction-") as folder:
        path = Path(folder) / "vehicle_tracks_bench.csv"
        start = time.perf_counter()
        write_recording(recording, path)
        write_s = time.perf_counter() - start
        reads_s = []
        for _ in range(repeats):
            start = time.perf_counter()
            read = read_recording(path)
            reads_s.append(time.perf_counter() - start)
        if read != recording:
            raise RuntimeError(f"bench_read_interaction: {path} read back differs")
        size_mb = path.stat().st_size / 1e6
    return {
        "rows": float(rows),
        "file_mb": size_mb,
        "write_s": write_s,
        "read_best_s": min(reads_s),
        "read_median_s": median(reads_s),
    }
