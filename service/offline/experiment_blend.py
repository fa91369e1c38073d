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
those k observations, at the shares the scene has then); and
`{split}_blend_shares`, each recording's shares at its end, (plan, e2e,
cv). The shares are learnt from the fallback samples' predictions made at
their current frames in both.

The all-blend (`{split}_ade_blend_all`, `_fde_blend_all`,
`_ade_blend_all_delayed`, `_fde_blend_all_delayed`, `{split}_blend_all_shares`;
offline only): the
samples the detector does not move are blended too, by a second state per
recording over those samples alone (`blended_trusted`): the same online
choice over the same shares, but its prior holds e2e alone where the
fallback's holds the plan. The detector then only says which of the two
blends a sample takes. In the delay-aware rows a sample is trusted at its
current frame unless its detector fires there (the robot does not know yet
that it will fire later), and takes the trusted blend until its fire step.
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
from service.plan_blend import CV, E2E, PLAN, SHARES, BlendState


@dataclass(frozen=True, eq=False)
class BlendReplay:
    """The fallback of a split's fired samples: their blended means (B, F, 2)
    (the plan where not fired) and each recording's shares over its frames,
    (first frame, (T, 3)): the shares a sample made at first + t would take."""

    fallback_xy_m: FloatArray
    shares: dict[str, tuple[int, FloatArray]]

    def shares_at(self, recording: str, frame: int) -> FloatArray:
        first, trace = self.shares[recording]
        return trace[min(max(frame - first, 0), len(trace) - 1)]

    def last_shares(self) -> dict[str, list[float]]:
        return {name: [float(w) for w in trace[-1]] for name, (_, trace) in self.shares.items()}


def blended_fallback(
    samples: Sequence[Sample],
    observed_xy_m: FloatArray,
    fired: BoolArray,
    means_xy_m: FloatArray,
) -> BlendReplay:
    """The blend of each fired sample's plan, e2e and Kalman means (B, 3, F,
    2) (SHARES' column order) at its scene's shares when it was made (module
    docstring). observed_xy_m (B, F, 2): what was observed of each target
    after its current frame."""
    horizon = means_xy_m.shape[2]
    out = means_xy_m[:, 0].copy()
    traces: dict[str, tuple[int, FloatArray]] = {}
    by_recording: dict[str, list[int]] = defaultdict(list)
    for i in np.flatnonzero(fired).tolist():
        by_recording[samples[i].source].append(i)
    for recording, rows in by_recording.items():
        made = np.array([samples[i].frame_id for i in rows], dtype=np.int64)
        order = np.argsort(made, kind="stable")
        rows_sorted, made = np.asarray(rows)[order], made[order]
        state = BlendState()
        frames = range(int(made[0]), int(made[-1]) + horizon + 1)
        trace = np.empty((len(frames), SHARES.shape[1]))
        start = 0
        for t, frame in enumerate(frames):
            step = frame - state.made_frame - 1
            seen = (step >= 0) & (step < horizon)
            ids = state.ids[seen]
            state.observe(frame, ids, observed_xy_m[ids, step[seen]])
            trace[t] = shares = state.shares()
            stop = int(np.searchsorted(made, frame, side="right"))
            if stop > start:
                new = rows_sorted[start:stop]
                out[new] = np.einsum("k,nkfc->nfc", shares, means_xy_m[new])
                state.add(frame, new, means_xy_m[new])
                start = stop
        traces[recording] = (frames.start, trace)
    return BlendReplay(out, traces)


# the trusted blend's columns: e2e first (the source its prior holds), then plan, cv
_TRUSTED_ORDER: Final = np.array([E2E, PLAN, CV])
_FROM_TRUSTED: Final = np.argsort(_TRUSTED_ORDER)


def blended_trusted(
    samples: Sequence[Sample],
    observed_xy_m: FloatArray,
    trusted: BoolArray,
    means_xy_m: FloatArray,
) -> BlendReplay:
    """The all-blend's second state (module docstring): each trusted sample's
    blend of its three means (B, 3, F, 2, SHARES' column order) at its
    recording's trusted shares when it was made, learnt from the trusted
    samples alone, starting from e2e alone. Shares in SHARES' column order;
    the untrusted rows' means are e2e's."""
    replay = blended_fallback(samples, observed_xy_m, trusted, means_xy_m[:, _TRUSTED_ORDER])
    shares = {k: (first, trace[:, _FROM_TRUSTED]) for k, (first, trace) in replay.shares.items()}
    return BlendReplay(replay.fallback_xy_m, shares)


def _delayed(
    replay: BlendReplay,
    split: SplitOutcome,
    fire_step: IntArray,
    e2e: Predictor,
    cv_route: Predictor,
    before_xy_m: FloatArray | None = None,
) -> FloatArray:
    """(B, F, 2) what a robot had (module docstring); before the fire step
    `before_xy_m` (B, F, 2), e2e's means by default (the all-blend: the trusted
    blend's)."""
    horizon = split.truth_xy_m.shape[1]
    out = (split.e2e_xy_m if before_xy_m is None else before_xy_m).copy()
    now = fire_step == 0
    out[now] = replay.fallback_xy_m[now]
    later = np.flatnonzero((fire_step > 0) & (fire_step < horizon))
    steps = fire_step[later]
    sources = [split.later_plans(later, steps)]
    sources += [split.later_means(p, later, steps) for p in (e2e, cv_route)]
    for i, k, plan, own, kalman in zip(later.tolist(), steps.tolist(), *sources):
        sample = split.samples[i]
        shares = replay.shares_at(sample.source, sample.frame_id + k)
        out[i, k:] = shares[PLAN] * plan + shares[E2E] * own + shares[CV] * kalman
    return out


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
            replay = blended_fallback(split.samples, observed, fired, means)
            trusted = blended_trusted(split.samples, observed, ~fired, means)
            trusted_then = blended_trusted(split.samples, observed, fire_step != 0, means)
            hybrids = {
                "blend": np.where(fired[:, None, None], replay.fallback_xy_m, split.e2e_xy_m),
                "blend_delayed": _delayed(replay, split, fire_step, e2e, cv_route),
                "blend_all": np.where(
                    fired[:, None, None], replay.fallback_xy_m, trusted.fallback_xy_m
                ),
                "blend_all_delayed": _delayed(
                    replay, split, fire_step, e2e, cv_route, trusted_then.fallback_xy_m
                ),
            }
            for key, hybrid in hybrids.items():
                d = displacement_m(hybrid, split.truth_xy_m)
                row[f"{name}_ade_{key}"] = float(d.mean())
                row[f"{name}_fde_{key}"] = float(d[:, -1].mean())
            row[f"{name}_blend_shares"] = replay.last_shares()
            row[f"{name}_blend_all_shares"] = trusted.last_shares()
