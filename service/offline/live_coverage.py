"""How well the stds a service published mean what they say: the coverage of
their 1- and 2-sigma regions (detectors.calibration: the 68.27 % and 95.45 %
ellipses of each step's published Student-t) over the recorded positions, per published
source and horizon bucket, from a decision log's "std" (`hybrid-predict
evaluate`, the report's "coverage").

An agent-frame's step counts where the recording has the agent's position at
that step (not only where its whole future is recorded: the coverage of the
early steps would otherwise leave out every agent about to leave). The radii
are detectors.calibration.normalised_radius of the published predictions, with
independent axes (the service publishes no correlation), made the radius a
Gaussian puts at the same level (`gaussian_radius`, from the log's "tail").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from detectors.calibration import BUCKET_STEPS, LEVELS, bucket_names, coverage_by_bucket
from replay.arrays import FloatArray, IntArray


def coverage_by_source(
    radius: FloatArray, source: IntArray, sources: tuple[str, ...]
) -> dict[str, Any] | None:
    """Per source (code i of `sources` in `source` (A,)) with any resolved step
    of the radii (A, F): resolved steps and, per level, the coverage per
    horizon bucket; None when the log has no stds."""
    d = np.asarray(radius, dtype=np.float64)
    if d.size == 0 or not np.isfinite(d).any():
        return None
    out: dict[str, Any] = {
        "levels": list(LEVELS),
        "buckets": bucket_names(d.shape[1], BUCKET_STEPS),
        "sources": {},
    }
    for code, name in enumerate(sources):
        mine = d[source == code]
        resolved = int(np.isfinite(mine).sum())
        if resolved:
            out["sources"][name] = {
                "resolved_steps": resolved,
                "coverage": [coverage_by_bucket(mine, 1.0, level).tolist() for level in LEVELS],
            }
    return out


def format_coverage(coverage: dict[str, Any] | None) -> list[str]:
    """Table lines: one per source, the coverage per bucket at each level (%)."""
    if coverage is None:
        return ["coverage: the log has no published stds (written before they were logged)"]
    levels = " / ".join(f"{100 * lv:.1f}" for lv in coverage["levels"])
    lines = [f"coverage of the published regions, % (nominal {levels}), steps by bucket:"]
    for name, row in coverage["sources"].items():
        cells = [
            f"{bucket} " + "/".join(f"{100 * level[b]:.0f}" for level in row["coverage"])
            for b, bucket in enumerate(coverage["buckets"])
        ]
        lines.append(f"  {name:<5} {', '.join(cells)} ({row['resolved_steps']} steps)")
    return lines
