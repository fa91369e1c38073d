"""Calibrated uncertainty: the published std of every source means what it says.

Every prediction is a Gaussian per future step (predictors.prediction). This
module rescales its std, per source (`replay.types.Source`: e2e, plan, cv) and
horizon step, so that its regions cover the observed positions at their
nominal rates, offline from validation data and online from the observations
that arrive after each prediction (detectors/ reads those already: see
detectors/online.py).

Regions. A step's prediction (mean m, per-axis std sx, sy, correlation rho)
has the normalised radius of an observed position z

    d = sqrt(q),  q = (ex^2 - 2 rho ex ey + ey^2) / (1 - rho^2),  e = (z - m) / s

(the Mahalanobis distance; (ex/sx)^2 + (ey/sy)^2 for independent axes). Its
`level` region is the ellipse d <= r(level). For a 2-D Gaussian r(level) =
sqrt(-2 ln(1 - level)), the chi-square quantile with 2 degrees of freedom.
The "1-sigma" and "2-sigma" regions are the levels LEVELS = (68.27 %,
95.45 %), the 1-D Gaussian's +-1 and +-2 std shares: r = 1.515 and 2.486.

Tails. Errors are often not Gaussian up to a scale: a mix of easy and hard
agents (a standing car that stays put or drives off) has heavier tails, and
then no single std puts both levels at nominal (the planner's 2-sigma level
needed a scale 1.16 - 1.30 times its 1-sigma level's). So a published step
is a bivariate Student-t with nu = 1 / tail degrees of freedom (tail 0: the
Gaussian, its limit), given by its std (the std it has, not its scale) and
its tail. Its level region, in units of the std, is

    r(level, tail)^2 = (1 - 2 tail) ((1 - level)^(-2 tail) - 1) / tail

((x' S^-1 x) / 2 of a 2-D t with scale S is F(2, nu) distributed, whose CDF
is 1 - (1 + 2 f / nu)^(-nu / 2); its covariance is S nu / (nu - 2)). tail is
at most TAIL_MAX = 0.4 (nu >= 2.5: a finite std). r(level, 0) is the
Gaussian's radius, and r(95.45 %) / r(68.27 %) grows with the tail from
1.641; `TailShape` turns the two radii a calibration needs into the std
scale and tail that give them: exactly where their ratio is at least the
Gaussian's and at most TAIL_MAX's, else the nearest tail and the scale that
splits the miss between the levels (equal and opposite coverage errors, to
first order). Multiplying the std by a scale s divides d by s, so a region
of the scaled prediction is the raw one grown by s.

Offline (`OfflineCalibration.fit`): split conformal on the normalised radius of
validation predictions, per source, step and level: the conformal quantile of
d / r_k (the ceil((n + 1) level)-th smallest: the split-conformal finite-sample
correction), then `TailShape` makes the two level radii one std scale and tail.
Saved and loaded as JSON, atomically (replay.files); a file that is not a
calibration is refused with its name in the error. Version 1 files (one
Gaussian scale per step, before the tails) are read as tail 0.

Online (`OnlineCalibrator`): adaptive conformal inference (Gibbs & Candes 2021)
on the two coordinates of the shape, per (source, horizon bucket): the log
of a correction c on top of the offline scale, and a correction t on top of
the offline tail, published std = raw std * offline scale[step] * exp(c[bucket])
and tail = offline tail[step] + t[bucket] (clipped to [0, TAIL_MAX]). The
observation of an agent at frame t resolves step j = t - t0 of every
outstanding prediction of that agent made at t0 = t - j (j = 1..F). After each
frame, per (source, bucket) with resolved steps, with e_k the mean over the
frame's resolved steps of miss_k - alpha_k (alpha_k = 1 - level_k, miss_k =
1 where d lies outside the level's region of the shape in effect),

    c += gamma (e_1 + e_2),    t += gamma_tail (e_2 - e_1):

the scale grows while the regions miss more than they should and the tail
while the 2-sigma region misses more than the 1-sigma one, so the fixed point
is both levels at nominal (where the tail is clipped, at 0 or TAIL_MAX: equal
and opposite errors). Under an abrupt widening both levels miss and the scale
moves first; the tail moves only by the difference. A frame counts
once whatever the number of agents in it (gamma is per frame: 1 / gamma frames
is the time constant, the same for 5 agents as for 100). The miss is judged
with the shape in effect when the step resolves (a quantile tracker), not the
one the prediction was published with: feedback arrives up to F frames late,
and an integrator acting on F-frame-old decisions would oscillate at any
useful gamma. As in ACI, while c and t stay bounded the long-run average of
each e_k goes to 0 at rate 1 / (gamma T). c is clipped to
+-max_log_correction (a factor of 100 either way), t to +-TAIL_MAX.

Defaults (OnlineCalibrationConfig): buckets of one step and gamma = 0.05 per
frame. On the QUICK experiments' validation streams (no shift, where the
online correction should leave the offline fit alone) 10-step buckets moved
the in-distribution coverage off by up to 7.9 points at gamma 0.05 (10.2 at
0.1): one correction for ten steps undoes the per-step offline fit whenever
the steps of a bucket disagree; one-step buckets stayed within 4.7 at every
gamma tried (0.01-0.1). gamma 0.05: about 2 s to follow a shift. gamma_tail
= 0.02: on the quick coverage table (service.offline.coverage) no online
cell moved by more than 1.2 points in distribution and 3.5 under shift
between 0.005 and 0.05.

State is explicit (`init` / `add` / `update` / `forget`, like the online
detector's OnlineState): a `CalibrationState` holds the corrections and the
outstanding raw predictions in a ring of F + 1 frames, capacity rows each
(grown when a frame brings more), so a frame costs a few vectorised numpy
passes over the ring and never a copy of it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from predictors.prediction import Prediction, Predictor
from replay.arrays import BoolArray, FloatArray, IntArray
from replay.files import atomic_write_text
from replay.types import FUTURE_FRAMES, Sample, Source

# the 1-D Gaussian's +-1 std and +-2 std shares, erf(k / sqrt 2)
LEVELS: Final = (math.erf(1 / math.sqrt(2)), math.erf(2 / math.sqrt(2)))
BUCKET_STEPS: Final = 10  # horizon buckets of 1 s: steps 1-10, 11-20, 21-30
SOURCES: Final = tuple(Source)  # the order of every per-source table
_SOURCE_INDEX: Final[dict[str, int]] = {s: i for i, s in enumerate(SOURCES)}  # also by value
DENSE_IDS: Final = 1 << 20  # owners below this are found by a lookup table, others by search
TAIL_MAX: Final = 0.4  # 1 / nu at most: nu >= 2.5, a finite std
FORMAT: Final = "hybrid-predict calibration"
VERSION: Final = 2
READABLE_VERSIONS: Final = (1, 2)  # 1: Gaussian scales only (tail 0)


def region_radii(level: float, tail: FloatArray | float = 0.0) -> FloatArray:
    """The `level` region's radius in units of the std, per tail (module
    docstring: the Student-t with 1 / tail degrees of freedom; 0: the
    Gaussian); tails are clipped to [0, TAIL_MAX]."""
    if not 0 < level < 1:
        raise ValueError(f"a coverage level must be in (0, 1), got {level}")
    xi = np.clip(np.asarray(tail, dtype=np.float64), 0.0, TAIL_MAX)
    g = -math.log1p(-level)
    heavy = xi > 1e-12
    r2 = np.where(heavy, np.expm1(2.0 * g * xi) / np.where(heavy, xi, 1.0), 2.0 * g)
    return np.asarray(np.sqrt(r2 * (1.0 - 2.0 * xi)))


def gaussian_radius(radius: FloatArray, tail: FloatArray | float = 0.0) -> FloatArray:
    """The radius a Gaussian puts at the level a Student-t of that tail puts
    `radius` (both in units of the std): d <= region_radii(p, tail) exactly
    where gaussian_radius(d, tail) <= region_radius(p), for every level p
    (the t's radius CDF, 1 - (1 + tail q / (1 - 2 tail))^(-1 / (2 tail)) at
    q = d^2, read back through the Gaussian's). Tail 0 returns the radius."""
    q = np.asarray(radius, dtype=np.float64) ** 2
    heavy, safe, log_u = _t_log_u(q, tail)
    return np.asarray(np.sqrt(np.where(heavy, log_u / safe, q)))


def _t_log_u(q: FloatArray, tail: FloatArray | float) -> tuple[BoolArray, FloatArray, FloatArray]:
    """ln u, u = 1 + tail q / (1 - 2 tail), of squared std-unit radii q: the
    Student-t's radius CDF is 1 - u^(-1 / (2 tail)). Returns (heavy, safe,
    ln u): where the tail is 0 (not heavy) safe holds a stand-in tail and the
    caller takes the Gaussian's value instead."""
    xi = np.clip(np.asarray(tail, dtype=np.float64), 0.0, TAIL_MAX)
    heavy = xi > 1e-12
    safe = np.where(heavy, xi, 0.25)
    return heavy, safe, np.log1p(safe * q / (1.0 - 2.0 * safe))


def region_radius(level: float, tail: float = 0.0) -> float:
    """`region_radii` of one tail (0: the 2-D Gaussian's radius)."""
    return float(region_radii(level, tail))


class TailShape:
    """The std scale and tail whose two `levels` regions have given radii
    (module docstring, Tails): `fit(r_low, r_high)` for radii in units of the
    raw std, elementwise."""

    GRID: Final = 2001

    def __init__(self, levels: Sequence[float] = LEVELS) -> None:
        if len(levels) != 2 or not levels[0] < levels[1]:
            raise ValueError(f"TailShape needs two rising levels, got {tuple(levels)}")
        self.levels = (float(levels[0]), float(levels[1]))
        self._tail = np.linspace(0.0, TAIL_MAX, self.GRID)
        self._ratio = region_radii(self.levels[1], self._tail) / region_radii(
            self.levels[0], self._tail
        )

    def fit(self, r_low: FloatArray, r_high: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(scale, tail), each shaped as the radii."""
        low = np.asarray(r_low, dtype=np.float64)
        high = np.asarray(r_high, dtype=np.float64)
        tail = np.interp(high / low, self._ratio, self._tail)  # clamped to the grid's ends
        r_low, r_high = region_radii(self.levels[0], tail), region_radii(self.levels[1], tail)
        # each level's own log scale, weighted by how fast its coverage moves with
        # it: equal and opposite coverage errors to first order (they are equal
        # scales unless the tail was clamped)
        w_low, w_high = _coverage_slope(r_low, tail), _coverage_slope(r_high, tail)
        log_scale = (w_low * np.log(low / r_low) + w_high * np.log(high / r_high)) / (
            w_low + w_high
        )
        return np.exp(log_scale), tail


def _coverage_slope(radius: FloatArray, tail: FloatArray) -> FloatArray:
    """d coverage / d ln radius of the Student-t of `tail` at `radius` (std units):
    d^2 u^(-1 / (2 tail) - 1) / (1 - 2 tail), u = 1 + tail d^2 / (1 - 2 tail)
    (the Gaussian's d^2 exp(-d^2 / 2) at tail 0)."""
    q = np.asarray(radius, dtype=np.float64) ** 2
    heavy, safe, log_u = _t_log_u(q, tail)
    t_slope = q * np.exp(-(1.0 / (2.0 * safe) + 1.0) * log_u) / (1.0 - 2.0 * safe)
    return np.asarray(np.where(heavy, t_slope, q * np.exp(-0.5 * q)))


def normalised_radius(prediction: Prediction, truth_xy_m: FloatArray) -> FloatArray:
    """(B, F') Mahalanobis distance d of the (B, F', 2) positions (F' <= F) from
    each step's mean, in units of its std; NaN where a position is NaN."""
    truth = np.asarray(truth_xy_m, dtype=np.float64)
    if truth.ndim != 3 or truth.shape[0] != len(prediction) or truth.shape[1] > prediction.steps:
        raise ValueError(
            f"truth must be (B={len(prediction)}, F'<={prediction.steps}, 2), got {truth.shape}"
        )
    n = truth.shape[1]
    z = (truth - prediction.mean_xy_m[:, :n]) / prediction.std_xy_m[:, :n]
    return np.sqrt(_quad(z, prediction.correlation[:, :n]))


def _quad(z: FloatArray, rho: FloatArray) -> FloatArray:
    zx, zy = z[..., 0], z[..., 1]
    return (zx * zx - 2.0 * rho * zx * zy + zy * zy) / (1.0 - rho * rho)


def bucket_of_step(steps: int, bucket_steps: int = BUCKET_STEPS) -> IntArray:
    """(steps,) the horizon bucket of each step (0-based index j: bucket j // bucket_steps)."""
    if bucket_steps < 1:
        raise ValueError(f"bucket_steps must be >= 1, got {bucket_steps}")
    return np.arange(steps) // bucket_steps


def bucket_names(steps: int = FUTURE_FRAMES, bucket_steps: int = BUCKET_STEPS) -> list[str]:
    """'1-10', '11-20', ...: the buckets' steps, 1-based as frames after the prediction."""
    return [
        f"{b * bucket_steps + 1}-{min((b + 1) * bucket_steps, steps)}"
        for b in range(-(-steps // bucket_steps))
    ]


def coverage_by_bucket(
    radius: FloatArray,
    scale: FloatArray | float = 1.0,
    level: float = LEVELS[0],
    bucket_steps: int = BUCKET_STEPS,
    tail: FloatArray | float = 0.0,
) -> FloatArray:
    """(buckets,) share of the finite (B, F) radii (in units of the raw std)
    inside the `level` region of the prediction with its std times `scale`
    and that `tail` (each (F,), (B, F) or a number; tail 0: the Gaussian)."""
    d = np.asarray(radius, dtype=np.float64)
    inside = d <= np.asarray(scale, dtype=np.float64) * region_radii(level, tail)
    finite = np.isfinite(d)
    bucket = bucket_of_step(d.shape[1], bucket_steps)
    hits = np.bincount(bucket, (inside & finite).sum(axis=0))
    counts = np.bincount(bucket, finite.sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, hits / np.maximum(counts, 1), np.nan)


def conformal_scale(
    radius: FloatArray, levels: Sequence[float] = LEVELS
) -> tuple[float, list[float]]:
    """The one Gaussian scale for `levels` of the finite radii (N,), the one
    minimising max_k |#{d <= s r_k} / (n + 1) - level_k| (a diagnostic: what a
    Gaussian could do), and each level's own split-conformal scale
    (`conformal_level_scales`: what the calibration fits)."""
    d = _sorted_finite(radius)
    n = d.size
    radii = np.array([region_radius(p) for p in levels])
    nominal = np.asarray(levels, dtype=np.float64)
    # the coverage is a step function of s: its jumps are the candidates
    candidates = np.unique((d[None, :] / radii[:, None]).ravel())
    counts = np.searchsorted(d, candidates[None, :] * radii[:, None], side="right")
    error = np.abs(counts / (n + 1) - nominal[:, None]).max(axis=0)
    return float(candidates[int(np.argmin(error))]), conformal_level_scales(d, levels)


def conformal_level_scales(radius: FloatArray, levels: Sequence[float] = LEVELS) -> list[float]:
    """Each level's own split-conformal Gaussian scale of the finite radii (N,):
    the ceil((n + 1) level)-th smallest over the Gaussian's radius."""
    d = _sorted_finite(radius)
    n = d.size
    own = []
    for p in levels:
        k = min(n, math.ceil((n + 1) * p))  # the conformal order statistic, 1-based
        own.append(float(d[k - 1] / region_radius(p)))
    return own


def _sorted_finite(radius: FloatArray) -> FloatArray:
    d = np.sort(np.asarray(radius, dtype=np.float64).ravel())
    d = d[np.isfinite(d)]
    if d.size == 0:
        raise ValueError("conformal scale: no finite radius to fit on")
    return d


# ---- offline ----------------------------------------------------------------------


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; the message names the file."""


@dataclass(frozen=True, eq=False)
class OfflineCalibration:
    """Per source a (F,) scale on the std and a (F,) tail (module docstring). A
    source it holds no scale for is published as it is (scale 1, tail 0), one
    with no tail as a Gaussian. level_scales: per source the (L, F) scale each
    level alone needs in a Gaussian (what the fit starts from); samples: per
    source the number of validation predictions fitted on; meta: what the
    caller wants kept with it (data fingerprint, experiment, ...)."""

    scales: dict[Source, FloatArray]
    levels: tuple[float, ...] = LEVELS
    steps: int = FUTURE_FRAMES
    level_scales: dict[Source, FloatArray] = field(default_factory=dict)
    samples: dict[Source, int] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    tails: dict[Source, FloatArray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        TailShape(self.levels)  # two rising levels in (0, 1)
        for source, scale in self.scales.items():
            if not isinstance(source, Source):
                raise ValueError(f"calibration: {source!r} is not a Source")
            if scale.shape != (self.steps,) or not np.all(np.isfinite(scale) & (scale > 0)):
                raise ValueError(
                    f"calibration: the {source.value} scales must be {self.steps} finite "
                    f"positive numbers, got shape {scale.shape}"
                )
        for source, tail in self.tails.items():
            if source not in self.scales:
                raise ValueError(f"calibration: a {source!r} tail with no scale")
            if tail.shape != (self.steps,) or not np.all((tail >= 0) & (tail <= TAIL_MAX)):
                raise ValueError(
                    f"calibration: the {source.value} tails must be {self.steps} numbers "
                    f"in [0, {TAIL_MAX}], got shape {tail.shape}"
                )

    @classmethod
    def identity(
        cls, steps: int = FUTURE_FRAMES, levels: Sequence[float] = LEVELS
    ) -> OfflineCalibration:
        """No offline correction (every scale 1)."""
        return cls({s: np.ones(steps) for s in SOURCES}, tuple(levels), steps)

    @classmethod
    def fit(
        cls,
        radii: Mapping[Source, FloatArray],
        levels: Sequence[float] = LEVELS,
        meta: Mapping[str, Any] | None = None,
    ) -> OfflineCalibration:
        """Per source and step the conformal scale of each level of the (N, F)
        normalised radii of validation predictions (`normalised_radius`), made
        one std scale and tail (`TailShape`)."""
        if not radii:
            raise ValueError("OfflineCalibration.fit needs the radii of at least one source")
        steps = {np.asarray(d).shape[1] for d in radii.values()}
        if len(steps) != 1:
            raise ValueError(f"OfflineCalibration.fit: the sources have different steps {steps}")
        (f,) = steps
        shape = TailShape(levels)
        gauss = np.array([region_radius(p) for p in shape.levels])[:, None]
        scales, tails, level_scales, samples = {}, {}, {}, {}
        for source, radius in radii.items():
            d = np.asarray(radius, dtype=np.float64)
            own = np.array([conformal_level_scales(d[:, j], levels) for j in range(f)]).T  # (L, F)
            key = Source(source)
            scales[key], tails[key] = shape.fit(own[0] * gauss[0], own[1] * gauss[1])
            level_scales[key] = own
            samples[key] = int(d.shape[0])
        return cls(scales, tuple(levels), f, level_scales, samples, dict(meta or {}), tails)

    @classmethod
    def fit_samples(
        cls,
        predictors: Mapping[Source, Predictor],
        samples: Sequence[Sample],
        levels: Sequence[float] = LEVELS,
        meta: Mapping[str, Any] | None = None,
    ) -> OfflineCalibration:
        """`fit` on each source's predictions of validation samples against
        their recorded futures."""
        if not samples:
            raise ValueError("OfflineCalibration.fit_samples needs at least one sample")
        truth = np.stack([s.future_xy_m for s in samples])
        radii = {
            source: normalised_radius(predictor.predict_samples(samples), truth)
            for source, predictor in predictors.items()
        }
        return cls.fit(radii, levels, meta)

    def scale(self, source: Source) -> FloatArray:
        """(F,) the multipliers of `source`'s std (ones where not fitted)."""
        held = self.scales.get(Source(source))
        return np.ones(self.steps) if held is None else held

    def tail(self, source: Source) -> FloatArray:
        """(F,) `source`'s tails (zeros, the Gaussian, where not fitted)."""
        held = self.tails.get(Source(source))
        return np.zeros(self.steps) if held is None else held

    def table(self) -> FloatArray:
        """(len(SOURCES), F) the scales in SOURCES order."""
        return np.stack([self.scale(s) for s in SOURCES])

    def tail_table(self) -> FloatArray:
        """(len(SOURCES), F) the tails in SOURCES order."""
        return np.stack([self.tail(s) for s in SOURCES])

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "levels": list(self.levels),
            "steps": self.steps,
            "scales": {s.value: v.tolist() for s, v in self.scales.items()},
            "tails": {s.value: v.tolist() for s, v in self.tails.items()},
            "level_scales": {s.value: v.tolist() for s, v in self.level_scales.items()},
            "samples": {s.value: n for s, n in self.samples.items()},
            "meta": self.meta,
        }

    @classmethod
    def from_json(cls, doc: object, name: str = "<calibration>") -> OfflineCalibration:
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise CalibrationFileError(f"{name}: not a calibration file (no format {FORMAT!r})")
        if doc.get("version") not in READABLE_VERSIONS:
            raise CalibrationFileError(
                f"{name}: calibration version {doc.get('version')!r}, this code reads "
                f"{' and '.join(map(str, READABLE_VERSIONS))}"
            )
        try:
            steps = int(doc["steps"])
            scales = {
                Source(k): np.asarray(v, dtype=np.float64) for k, v in dict(doc["scales"]).items()
            }
            level_scales = {
                Source(k): np.asarray(v, dtype=np.float64)
                for k, v in dict(doc.get("level_scales", {})).items()
            }
            tails = {
                Source(k): np.asarray(v, dtype=np.float64)
                for k, v in dict(doc.get("tails", {})).items()
            }
            samples = {Source(k): int(v) for k, v in dict(doc.get("samples", {})).items()}
            meta = dict(doc.get("meta", {}))
            levels = tuple(float(p) for p in doc["levels"])
            return cls(scales, levels, steps, level_scales, samples, meta, tails)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationFileError(f"{name}: not a usable calibration ({exc})") from exc

    def save(self, path: Path | str) -> None:
        atomic_write_text(path, json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path | str) -> OfflineCalibration:
        try:
            doc = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationFileError(f"{path}: cannot read a calibration ({exc})") from exc
        return cls.from_json(doc, str(path))


# ---- online -------------------------------------------------------------------------


@dataclass(frozen=True)
class OnlineCalibrationConfig:
    """gamma: the ACI step on the log scale correction, per frame; gamma_tail:
    on the tail correction; bucket_steps: the horizon steps sharing one
    correction (module docstring: defaults); max_log_correction: |c| bound;
    capacity: initial rows per frame of the ring (it grows when needed)."""

    gamma: float = 0.05
    gamma_tail: float = 0.02
    bucket_steps: int = 1
    max_log_correction: float = math.log(100.0)
    capacity: int = 128

    def __post_init__(self) -> None:
        if not (self.gamma > 0 and self.gamma_tail >= 0):
            raise ValueError(
                f"OnlineCalibrationConfig: gamma must be > 0 and gamma_tail >= 0, "
                f"got {self.gamma}, {self.gamma_tail}"
            )
        if self.bucket_steps < 1:
            raise ValueError("OnlineCalibrationConfig.bucket_steps must be >= 1")
        if not self.max_log_correction > 0:
            raise ValueError("OnlineCalibrationConfig.max_log_correction must be > 0")
        if self.capacity < 1:
            raise ValueError("OnlineCalibrationConfig.capacity must be >= 1")


@dataclass(eq=False)
class CalibrationState:
    """One scene's online calibration.

    log_correction (sources, buckets): c, in SOURCES order; tail_correction
    (sources, buckets): t. The outstanding raw
    predictions, in a ring of R = F + 1 frames of C rows: made_frame (R,) the
    frame a ring slot holds (-1: none), used (R,) its rows in use, live (R, C)
    rows still watched, owner (R, C) the agent, source (R, C) its SOURCES
    index, mean / std (R, F, C, 2), rho (R, F, C): step-major, so the rows a
    frame resolves (one step per slot) are contiguous; correlated (R,) whether
    a slot holds a nonzero rho. resolved (sources, buckets)
    and missed (levels, sources, buckets): the steps resolved so far and those
    outside each level's region at the scale then in effect (a running tally).
    max_owner / dense_ids: how `update` finds an owner's observation."""

    log_correction: FloatArray
    tail_correction: FloatArray
    made_frame: IntArray
    used: IntArray
    live: BoolArray
    owner: IntArray
    source: IntArray
    mean_xy_m: FloatArray
    std_xy_m: FloatArray
    rho: FloatArray
    correlated: BoolArray
    resolved: IntArray
    missed: IntArray
    max_owner: int = -1  # the largest owner watched
    dense_ids: bool = True  # every owner watched in [0, DENSE_IDS): a lookup table finds them

    @property
    def capacity(self) -> int:
        return int(self.owner.shape[1])

    def outstanding(self, frame: int) -> int:
        """The predictions watched that an observation at `frame` can resolve."""
        step = frame - self.made_frame
        on = (self.made_frame >= 0) & (step >= 1) & (step <= self.mean_xy_m.shape[1])
        return int(self.live[on].sum())

    def tally_coverage(self) -> FloatArray:
        """(levels, sources, buckets) share of the resolved steps inside each
        level's region so far (NaN where none resolved)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.resolved > 0, 1.0 - self.missed / self.resolved, np.nan)


class OnlineCalibrator:
    """Adaptive conformal calibration of the published stds (module docstring)."""

    def __init__(
        self,
        offline: OfflineCalibration | None = None,
        config: OnlineCalibrationConfig = OnlineCalibrationConfig(),
    ) -> None:
        self.offline = offline or OfflineCalibration.identity()
        self.config = config
        self.steps = self.offline.steps
        self.levels = self.offline.levels
        self.alpha = 1.0 - np.asarray(self.levels)
        self.bucket = bucket_of_step(self.steps, config.bucket_steps)
        self.buckets = int(self.bucket[-1]) + 1
        self.offline_table = self.offline.table()  # (sources, F)
        self.offline_tail = self.offline.tail_table()
        # (source, step) -> its (source, bucket) cell, flat
        self.cell_of = (np.arange(len(SOURCES))[:, None] * self.buckets + self.bucket).ravel()
        self.ring = np.arange(self.steps + 1)  # the ring's slots, for the blocks

    # -- state ------------------------------------------------------------------------

    def init(self) -> CalibrationState:
        """A scene's fresh state: no outstanding predictions, no correction."""
        ring, cap, f, ns, nb = (
            self.steps + 1,
            self.config.capacity,
            self.steps,
            len(SOURCES),
            self.buckets,
        )
        return CalibrationState(
            log_correction=np.zeros((ns, nb)),
            tail_correction=np.zeros((ns, nb)),
            made_frame=np.full(ring, -1, np.int64),
            used=np.zeros(ring, np.int64),
            live=np.zeros((ring, cap), bool),
            owner=np.zeros((ring, cap), np.int64),
            source=np.zeros((ring, cap), np.int64),
            mean_xy_m=np.zeros((ring, f, cap, 2)),
            std_xy_m=np.ones((ring, f, cap, 2)),
            rho=np.zeros((ring, f, cap)),
            correlated=np.zeros(ring, bool),
            resolved=np.zeros((ns, nb), np.int64),
            missed=np.zeros((len(self.levels), ns, nb), np.int64),
        )

    def add(
        self,
        state: CalibrationState,
        source: Source | Sequence[Source],
        prediction: Prediction,
        frame: int,
        owner: int | IntArray,
    ) -> CalibrationState:
        """Watch the raw (uncalibrated) predictions made at `frame` of the
        agents `owner` (one per row), of `source` (one for all rows, or one per
        row: a frame's published predictions in one call). Rows with a
        non-finite mean or std are skipped. Frames must not go back by more
        than F (a new stream: `init`); a frame whose ring slot holds a later
        one is ignored."""
        if prediction.steps != self.steps:
            raise ValueError(f"calibration: predictions must have {self.steps} steps")
        n = len(prediction)
        owners = np.broadcast_to(np.asarray(owner, dtype=np.int64), (n,))
        if isinstance(source, str):
            codes: int | IntArray = _SOURCE_INDEX[source]
        else:
            codes = np.fromiter((_SOURCE_INDEX[s] for s in source), np.int64, n)
        mean, std, rho = prediction.mean_xy_m, prediction.std_xy_m, prediction.rho
        ok = np.isfinite(mean.sum(axis=(1, 2)) + std.sum(axis=(1, 2)))
        if not ok.all():
            mean, std, owners = mean[ok], std[ok], owners[ok]
            rho = None if rho is None else rho[ok]
            codes = codes if isinstance(codes, int) else codes[ok]
        slot = frame % (self.steps + 1)
        if state.made_frame[slot] > frame or owners.size == 0:
            return state
        if state.made_frame[slot] != frame:
            state.made_frame[slot] = frame
            state.used[slot] = 0
            state.live[slot] = False
            state.correlated[slot] = False
        start = int(state.used[slot])
        stop = start + owners.size
        if stop > state.capacity:
            _grow(state, max(stop, 2 * state.capacity))
        at = slice(start, stop)
        state.mean_xy_m[slot, :, at] = mean.transpose(1, 0, 2)
        state.std_xy_m[slot, :, at] = std.transpose(1, 0, 2)
        if rho is not None and np.any(rho):
            if not state.correlated[slot]:  # rho is read from here on: zero the rows before
                state.rho[slot, :, :start] = 0.0
                state.correlated[slot] = True
            state.rho[slot, :, at] = rho.T
        elif state.correlated[slot]:
            state.rho[slot, :, at] = 0.0
        state.owner[slot, at] = owners
        state.source[slot, at] = codes
        state.live[slot, at] = True
        state.used[slot] = stop
        lo, hi = int(owners.min()), int(owners.max())
        state.max_owner = max(state.max_owner, hi)
        state.dense_ids = state.dense_ids and lo >= 0 and hi < DENSE_IDS
        return state

    def forget(self, state: CalibrationState, owners: IntArray | Sequence[int]) -> CalibrationState:
        """Stop watching the predictions of `owners` (agents gone or ids reused)."""
        gone = np.asarray(owners, dtype=np.int64)
        if gone.size:
            state.live &= ~np.isin(state.owner, gone)
        return state

    def update(
        self,
        state: CalibrationState,
        frame: int,
        owner: IntArray,
        observed_xy_m: FloatArray,
    ) -> CalibrationState:
        """The positions (A, 2) of the agents `owner` (A,) observed at `frame`:
        each resolves one step of every outstanding prediction of its agent
        made 1..F frames earlier; then one ACI step per (source, bucket)."""
        ids = np.asarray(owner, dtype=np.int64)
        xy = np.asarray(observed_xy_m, dtype=np.float64)
        if ids.ndim != 1 or xy.shape != (ids.size, 2):
            raise ValueError(
                f"update: owner (A,) and observed_xy_m (A, 2), got {ids.shape}, {xy.shape}"
            )
        ok = np.isfinite(xy).all(axis=1)
        if not ok.all():
            ids, xy = ids[ok], xy[ok]
        if ids.size == 0:
            return state
        f = self.steps
        step = frame - state.made_frame  # (R,), 1-based; the whole ring at once
        on = (step >= 1) & (step <= f)
        if not on.any():
            return state
        used = int(state.used.max())
        j = np.clip(step - 1, 0, f - 1)  # each slot's step (slots not on are masked)
        index = _observation_index(state, ids, state.owner[:, :used])
        hit = state.live[:, :used] & (index >= 0) & on[:, None]
        # np.take, not fancy indexing: several times faster here (numpy 2.4);
        # index -1 takes the last row, masked by hit
        observed = np.take(xy, index, axis=0)
        z = (observed - state.mean_xy_m[self.ring, j, :used]) / state.std_xy_m[self.ring, j, :used]
        if state.correlated[on].any():
            q = _quad(z, state.rho[self.ring, j, :used])
        else:
            q = z[..., 0] ** 2 + z[..., 1] ** 2
        self._resolve(state, state.source[:, :used], j, q, hit)
        return state

    def _resolve(
        self, state: CalibrationState, src: IntArray, j: IntArray, q: FloatArray, hit: BoolArray
    ) -> None:
        """The ACI step for the resolved rows `hit` (R, C) of the ring: their
        SOURCES index src (R, C), each slot's step j (R,) (0-based) and the
        squared raw radius q (R, C)."""
        rows = hit.ravel()
        at = np.compress(rows, (src * self.steps + j[:, None]).ravel())  # (source, step)
        q_hit = np.compress(rows, q.ravel())
        scale, tail = self.shape_table(state)
        cell = at if self.buckets == self.steps else np.take(self.cell_of, at)
        ncell = state.resolved.size
        count = np.bincount(cell, minlength=ncell)
        state.resolved += count.reshape(state.resolved.shape)
        error = []  # per level: missed - alpha count, per cell
        for k, level in enumerate(self.levels):
            r = np.take((scale * region_radii(level, tail)).ravel(), at)
            missed = np.bincount(np.compress(q_hit > r * r, cell), minlength=ncell)
            state.missed[k] += missed.reshape(state.resolved.shape)
            error.append(missed - self.alpha[k] * count)
        per_frame = 1.0 / np.maximum(count, 1)
        limit = self.config.max_log_correction
        correction = state.log_correction.reshape(-1)  # views: updated in place
        correction += self.config.gamma * per_frame * (error[0] + error[1])
        np.clip(correction, -limit, limit, out=correction)
        tail_correction = state.tail_correction.reshape(-1)
        tail_correction += self.config.gamma_tail * per_frame * (error[1] - error[0])
        np.clip(tail_correction, -TAIL_MAX, TAIL_MAX, out=tail_correction)

    # -- what to publish ------------------------------------------------------------

    def shape_table(self, state: CalibrationState) -> tuple[FloatArray, FloatArray]:
        """(sources, F) the multipliers of the raw std and the tails, SOURCES order."""
        scale = self.offline_table * np.exp(np.take(state.log_correction, self.bucket, axis=1))
        tail = self.offline_tail + np.take(state.tail_correction, self.bucket, axis=1)
        return scale, np.clip(tail, 0.0, TAIL_MAX)

    def scale_table(self, state: CalibrationState) -> FloatArray:
        """(sources, F) the multipliers of the raw std, SOURCES order."""
        return self.shape_table(state)[0]

    def scale(self, state: CalibrationState, source: Source) -> FloatArray:
        """(F,) the multipliers to apply to `source`'s raw std before publication."""
        return self.scale_table(state)[_SOURCE_INDEX[source]]

    def tail(self, state: CalibrationState, source: Source) -> FloatArray:
        """(F,) the tails `source`'s predictions are published with."""
        return self.shape_table(state)[1][_SOURCE_INDEX[source]]


def _observation_index(state: CalibrationState, ids: IntArray, owners: IntArray) -> IntArray:
    """Per owner (R, C) its row in the observed `ids` (A,), -1 where it is not
    observed: a lookup table while every id is small and non-negative (track
    ids), else a binary search."""
    lo, hi = int(ids.min()), int(ids.max())
    if state.dense_ids and lo >= 0 and hi < DENSE_IDS:
        table = np.full(max(hi, state.max_owner) + 1, -1, np.int64)
        table[ids] = np.arange(ids.size)
        return np.take(table, owners)
    order = np.argsort(ids, kind="stable")
    sorted_ids = np.take(ids, order)
    pos = np.minimum(np.searchsorted(sorted_ids, owners), ids.size - 1)
    return np.where(np.take(sorted_ids, pos) == owners, np.take(order, pos), -1)


def _grow(state: CalibrationState, capacity: int) -> None:
    """Room for `capacity` rows per ring slot, in place."""

    def pad(a: np.ndarray, axis: int, fill: float | bool | int) -> np.ndarray:
        shape = list(a.shape)
        shape[axis] = capacity
        out = np.full(shape, fill, dtype=a.dtype)
        out[(slice(None),) * axis + (slice(0, a.shape[axis]),)] = a
        return out

    state.live = pad(state.live, 1, False)
    state.owner = pad(state.owner, 1, 0)
    state.source = pad(state.source, 1, 0)
    state.mean_xy_m = pad(state.mean_xy_m, 2, 0.0)
    state.std_xy_m = pad(state.std_xy_m, 2, 1.0)
    state.rho = pad(state.rho, 2, 0.0)


def replay_stream(
    calibrator: OnlineCalibrator,
    predictions: Mapping[Source, Prediction],
    observed_xy_m: FloatArray,
    made_frame: IntArray,
    state: CalibrationState | None = None,
) -> tuple[dict[Source, FloatArray], dict[Source, FloatArray], CalibrationState]:
    """Offline, the service's loop over N independent predictions (one per
    sample, its own owner) made at `made_frame` (N,) by each source: frame by
    frame, the observations (N, F, 2) due then update the calibrator, then the
    frame's predictions are published at the scales and tails in effect
    (recorded) and watched. Returns per source the (N, F) published
    multipliers, per source their (N, F) tails, and the state."""
    made = np.asarray(made_frame, dtype=np.int64)
    observed = np.asarray(observed_xy_m, dtype=np.float64)
    n, f = made.shape[0], calibrator.steps
    if observed.shape != (n, f, 2):
        raise ValueError(
            f"replay_stream: observed_xy_m must be ({n}, {f}, 2), got {observed.shape}"
        )
    for source, prediction in predictions.items():
        if len(prediction) != n:
            raise ValueError(f"replay_stream: {len(prediction)} {source} predictions for {n}")
    state = calibrator.init() if state is None else state
    order = np.argsort(made, kind="stable")
    sorted_made = made[order]
    published = {Source(s): np.ones((n, f)) for s in predictions}
    tails = {Source(s): np.zeros((n, f)) for s in predictions}
    if n == 0:
        return published, tails, state
    frames = np.unique((sorted_made[:, None] + np.arange(f + 1)).ravel())
    for t in frames.tolist():
        lo, hi = np.searchsorted(sorted_made, [t - f, t])
        if hi > lo:  # made 1..F frames before t
            rows = order[lo:hi]
            calibrator.update(state, t, rows, observed[rows, t - made[rows] - 1])
        a, b = np.searchsorted(sorted_made, [t, t + 1])
        if b > a:  # made at t
            rows = order[a:b]
            scale, tail = calibrator.shape_table(state)
            for source, prediction in predictions.items():
                published[Source(source)][rows] = scale[_SOURCE_INDEX[source]]
                tails[Source(source)][rows] = tail[_SOURCE_INDEX[source]]
                calibrator.add(state, source, prediction.select(rows), t, rows)
    return published, tails, state
