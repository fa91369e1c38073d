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
current frame) with the blend in place of the plan alone;
`{split}_ade_blend_delayed` and `{split}_fde_blend_delayed`: what a robot
had, as the delay-aware rows of detectors.evaluation (e2e until the detector
fires k observations in, then the blend of the three predictions made from
those k observations); and `{split}_blend_shares`, each recording's shares at
its end, (plan, e2e, cv). In the paper's rows a fallback sample joins its
scene at its current frame with the predictions made then. In the
delay-aware rows it joins at its fire step with the predictions made then,
the ones published: the shares a sample takes never depend on a detector's
later decision.

The all-blend (`{split}_ade_blend_all`, `_fde_blend_all`,
`_ade_blend_all_delayed`, `_fde_blend_all_delayed`, `{split}_blend_all_shares`;
offline only): the samples the detector does not move are blended too, by a
second state per recording over those samples alone (`blended_trusted`): the
same online choice over the same shares, but its prior holds e2e alone where
the fallback's holds the plan. The detector then only says which of the two
blends a sample takes. In the delay-aware rows a sample is trusted at its
current frame unless its detector fires there (the robot does not know yet
that it will fire later), takes the trusted blend until its fire step, and
leaves the trusted state's losses there: the steps it resolves are those the
trusted blend published. (Resolved to the horizon, the failures the detector
catches later pulled the trusted shares towards the plan and onto the
samples e2e gets right: in the quick run of I, cusum's test ADE on the
samples that never fire was 0.442 against e2e's 0.319.)
The service does not run it: it plans only the agents on the planner, and
the trusted blend needs every agent's plan.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np

from detectors.base import Decisions
from detectors.evaluation import SplitOutcome
from predictors.prediction import Predictor, displacement_m
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.types import Sample
from service.plan_blend import CV, E2E, PLAN, BlendState


@dataclass(frozen=True, eq=False)
class BlendReplay:
    """The blend of a split's joined samples: their blended means (B, F, 2)
    (the first source's where a sample did not join) and each recording's
    shares (plan, e2e, cv) at its end."""

    fallback_xy_m: FloatArray
    final_shares: dict[str, FloatArray]

    def last_shares(self) -> dict[str, list[float]]:
        return {name: [float(w) for w in shares] for name, shares in self.final_shares.items()}


def blended_fallback(
    samples: Sequence[Sample],
    observed_xy_m: FloatArray,
    joined: BoolArray,
    means_xy_m: FloatArray,
    join_step: IntArray | None = None,
    resolve_steps: IntArray | None = None,
) -> BlendReplay:
    """The blend of each joined sample's plan, e2e and Kalman means (B, 3, F,
    2) (SHARES' column order) at its scene's shares when it joins (module
    docstring). observed_xy_m (B, F, 2): what was observed of each target
    after its current frame. join_step (B,), default 0: a sample joins its
    scene `join_step` frames after its current frame, with means made then
    (their step s is observation join_step + s). resolve_steps (B,), default
    F - join_step: how many of its steps the observations resolve; it is
    dropped from the scene's losses after them."""
    n, horizon = len(samples), means_xy_m.shape[2]
    join = np.zeros(n, dtype=np.int64) if join_step is None else np.asarray(join_step)
    limit = horizon - join if resolve_steps is None else np.asarray(resolve_steps)
    if np.any(limit > horizon - join):
        raise ValueError("blended_fallback: resolve_steps beyond what was observed")
    out = means_xy_m[:, 0].copy()
    final: dict[str, FloatArray] = {}
    by_recording: dict[str, list[int]] = defaultdict(list)
    for i in np.flatnonzero(joined).tolist():
        by_recording[samples[i].source].append(i)
    for recording, rows in by_recording.items():
        made = np.array([samples[i].frame_id + join[i] for i in rows], dtype=np.int64)
        order = np.argsort(made, kind="stable")
        rows_sorted, made = np.asarray(rows)[order], made[order]
        state = BlendState()
        start = 0
        for frame in range(int(made[0]), int(made[-1]) + horizon + 1):
            step = frame - state.made_frame - 1
            seen = (step >= 0) & (step < limit[state.ids])
            ids = state.ids[seen]
            state.observe(frame, ids, observed_xy_m[ids, join[ids] + step[seen]])
            stop = int(np.searchsorted(made, frame, side="right"))
            if stop > start:
                new = rows_sorted[start:stop]
                out[new] = np.einsum("k,nkfc->nfc", state.shares(), means_xy_m[new])
                state.add(frame, new, means_xy_m[new])
                start = stop
        final[recording] = state.shares()
    return BlendReplay(out, final)


# the trusted blend's columns: e2e first (the source its prior holds), then plan, cv
_TRUSTED_ORDER: Final = np.array([E2E, PLAN, CV])
_FROM_TRUSTED: Final = np.argsort(_TRUSTED_ORDER)


def blended_trusted(
    samples: Sequence[Sample],
    observed_xy_m: FloatArray,
    trusted: BoolArray,
    means_xy_m: FloatArray,
    resolve_steps: IntArray | None = None,
) -> BlendReplay:
    """The all-blend's second state (module docstring): each trusted sample's
    blend of its three means (B, 3, F, 2, SHARES' column order) at its
    recording's trusted shares when it was made, learnt from the trusted
    samples alone (each over its first resolve_steps steps, default all),
    starting from e2e alone. Shares in SHARES' column order; the untrusted
    rows' means are e2e's."""
    replay = blended_fallback(
        samples, observed_xy_m, trusted, means_xy_m[:, _TRUSTED_ORDER], None, resolve_steps
    )
    shares = {k: s[_FROM_TRUSTED] for k, s in replay.final_shares.items()}
    return BlendReplay(replay.fallback_xy_m, shares)


def _from_fire_step(
    split: SplitOutcome,
    observed_xy_m: FloatArray,
    fire_step: IntArray,
    means_xy_m: FloatArray,
    e2e: Predictor,
    cv_route: Predictor,
) -> tuple[BoolArray, FloatArray]:
    """(B, F) the steps at and after each sample's fire step, and (B, F, 2)
    what a robot had there (module docstring): the blend of the three
    predictions made at the fire step (means_xy_m (B, 3, F, 2) where it fires
    at the current frame), at the shares of a fallback state that each sample
    joins at its fire step; elsewhere the plan's current means."""
    horizon = split.truth_xy_m.shape[1]
    joins = (fire_step >= 0) & (fire_step < horizon)
    made_then = means_xy_m.copy()
    later = np.flatnonzero(joins & (fire_step > 0))
    steps = fire_step[later]
    sources = [split.later_plans(later, steps)]
    sources += [split.later_means(p, later, steps) for p in (e2e, cv_route)]
    for i, k, *made in zip(later.tolist(), steps.tolist(), *sources):
        made_then[i, :, : horizon - k] = np.stack(made)  # past F - k: never resolved nor read
    join = np.where(joins, fire_step, 0)
    blended = blended_fallback(split.samples, observed_xy_m, joins, made_then, join).fallback_xy_m
    after = joins[:, None] & (np.arange(horizon)[None, :] >= join[:, None])
    had = split.plan_xy_m.copy()
    for i in np.flatnonzero(joins).tolist():
        k = int(join[i])
        had[i, k:] = blended[i, : horizon - k]
    return after, had


def add_blend_metrics(
    rows: list[dict[str, Any]],
    decisions: dict[str, dict[str, Decisions]],
    splits: dict[str, SplitOutcome],
    e2e: Predictor,
    cv_route: Predictor,
    cv_route_xy_m: dict[str, FloatArray],
) -> None:
    """Write each detector row's blend metrics (module docstring) in place.
    e2e and cv_route: the predictors (their later predictions for the
    delay-aware rows); cv_route_xy_m: split -> cv_route's means (B, F, 2)."""
    sources = {
        name: (
            np.stack([split.plan_xy_m, split.e2e_xy_m, cv_route_xy_m[name]], axis=1),
            np.stack([o.target_xy_m for o in split.observed]),
        )
        for name, split in splits.items()
    }
    for row in rows:
        per_split = decisions.get(row["method"])
        if per_split is None:
            continue
        for name, split in splits.items():
            fired, fire_step = per_split[name].fired, per_split[name].fire_step
            means, observed = sources[name]
            horizon = split.truth_xy_m.shape[1]
            replay = blended_fallback(split.samples, observed, fired, means)
            trusted = blended_trusted(split.samples, observed, ~fired, means)
            until_fire = np.where((fire_step > 0) & (fire_step < horizon), fire_step, horizon)
            trusted_then = blended_trusted(
                split.samples, observed, fire_step != 0, means, until_fire
            )
            after, had_after = _from_fire_step(split, observed, fire_step, means, e2e, cv_route)
            after = after[..., None]
            hybrids = {
                "blend": np.where(fired[:, None, None], replay.fallback_xy_m, split.e2e_xy_m),
                "blend_delayed": np.where(after, had_after, split.e2e_xy_m),
                "blend_all": np.where(
                    fired[:, None, None], replay.fallback_xy_m, trusted.fallback_xy_m
                ),
                "blend_all_delayed": np.where(after, had_after, trusted_then.fallback_xy_m),
            }
            for key, hybrid in hybrids.items():
                d = displacement_m(hybrid, split.truth_xy_m)
                row[f"{name}_ade_{key}"] = float(d.mean())
                row[f"{name}_fde_{key}"] = float(d[:, -1].mean())
            row[f"{name}_blend_shares"] = replay.last_shares()
            row[f"{name}_blend_all_shares"] = trusted.last_shares()
