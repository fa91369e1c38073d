"""The service's hybrid in the offline tables: the fallback blended online.

The paper's hybrid publishes the plan alone wherever its detector fires. The
service publishes the blend of service.plan_blend instead, w_plan * plan +
w_e2e * e2e + w_cv * cv with one set of shares per scene chosen online from
what its fallback agents then did. This module replays that mechanism over a
split: each recording's samples in the order of their current frames form
one scene; every frame, the observations of the frame (the observed
positions a robot had: experiment III's are noisy) resolve one step of each
outstanding fallback sample, then the samples made at that frame on which
the detector fires take the shares the scene has then, and join it as
outstanding. The same BlendState does it as in the service, so the shares
come from the past only and never from the ground truth. `cv` is the Kalman
prediction along the sample's route (predictors.kalman.CvRoutePredictor),
the service's Kalman source.

Rows get `{split}_ade_blend` and `{split}_fde_blend`: the paper's hybrid
(the switch decided over the horizon, the prediction made at the sample's
current frame) with the blend in place of the plan alone, and
`{split}_blend_shares`, the scene shares of the last fallback sample per
recording, (plan, e2e, cv).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from detectors.base import Decisions
from detectors.evaluation import SplitOutcome
from predictors.prediction import displacement_m
from replay.arrays import BoolArray, FloatArray
from replay.types import Sample
from service.plan_blend import BlendState


def blended_fallback(
    samples: Sequence[Sample],
    observed_xy_m: FloatArray,
    fired: BoolArray,
    means_xy_m: FloatArray,
) -> tuple[FloatArray, dict[str, list[float]]]:
    """(B, F, 2) the blend of each fired sample's plan, e2e and Kalman means
    (B, 3, F, 2) (SHARES' column order) at its scene's shares when it was
    made (module docstring); rows not fired hold the plan. observed_xy_m (B, F,
    2) what was observed of each target after its current frame. Also each
    recording's last shares."""
    horizon = means_xy_m.shape[2]
    out = means_xy_m[:, 0].copy()
    last_shares: dict[str, list[float]] = {}
    by_recording: dict[str, list[int]] = defaultdict(list)
    for i in np.flatnonzero(fired).tolist():
        by_recording[samples[i].source].append(i)
    for recording, rows in by_recording.items():
        made = np.array([samples[i].frame_id for i in rows], dtype=np.int64)
        order = np.argsort(made, kind="stable")
        rows_sorted, made = np.asarray(rows)[order], made[order]
        state = BlendState()
        start = 0
        for frame in range(int(made[0]), int(made[-1]) + horizon + 1):
            step = frame - state.made_frame - 1
            seen = (step >= 0) & (step < horizon)
            ids = state.ids[seen]
            state.observe(frame, ids, observed_xy_m[ids, step[seen]])
            stop = int(np.searchsorted(made, frame, side="right"))
            if stop > start:
                new = rows_sorted[start:stop]
                shares = state.shares()
                out[new] = np.einsum("k,nkfc->nfc", shares, means_xy_m[new])
                state.add(frame, new, means_xy_m[new])
                last_shares[recording] = [float(w) for w in shares]
                start = stop
    return out, last_shares


def add_blend_metrics(
    rows: list[dict[str, Any]],
    decisions: dict[str, dict[str, Decisions]],
    splits: dict[str, SplitOutcome],
    cv_route_xy_m: dict[str, FloatArray],
) -> None:
    """Write each detector row's blend metrics (module docstring) in place;
    cv_route_xy_m: split -> the Kalman means along the route (B, F, 2)."""
    for row in rows:
        per_split = decisions.get(row["method"])
        if per_split is None:
            continue
        for name, split in splits.items():
            fired = per_split[name].fired
            e2e, plan = split.e2e_xy_m, split.plan_xy_m
            means = np.stack([plan, e2e, cv_route_xy_m[name]], axis=1)
            observed = np.stack([o.target_xy_m for o in split.observed])
            fallback, shares = blended_fallback(split.samples, observed, fired, means)
            hybrid = np.where(fired[:, None, None], fallback, e2e)
            d = displacement_m(hybrid, split.truth_xy_m)
            row[f"{name}_ade_blend"] = float(d.mean())
            row[f"{name}_fde_blend"] = float(d[:, -1].mean())
            row[f"{name}_blend_shares"] = shares
