"""The report of several decision logs of the same replay
(`hybrid-predict evaluate LOG...`): each scored on its own
(service.offline.evaluate), then compared over the agent-frames they all
evaluated.

Rows: like with like. Runs of different policies skip different frames (the
service keeps the latest frame under load), so each log scores its own set of
agent-frames. The report's `rows` (one per log, `evaluate`) are computed over
the *common* agent-frames: the keys (track file, wire frame, wire agent id)
that every given log evaluated (joined, with a whole recorded future). Its
ADE / FDE, source shares, e2e ADE and bad count are over those; its switches,
episodes, switch delays, missed episodes and false switches are events of the
log's own frame sequence (an episode or a switch cannot be cut to a subset of
frames) and are labelled so. `own_agent_frames` is what the log evaluated
alone, `dropped_agent_frames` what the intersection left out of it; the full
per-log report over its own agent-frames is kept under `logs`. With one log the
common agent-frames are its own.

Differences. Each row's mean ADE difference to the baseline row (the first
log, or `baseline`) over the common agent-frames, with a 95 % percentile
bootstrap interval (`bootstrap_means`): each resample draws, with replacement,
as many *agents* as the common agent-frames have -- an agent being a track of
the recording (track file, recorded agent id; the passes of `replay --loop`
are one agent) -- and takes all their common agent-frames; the statistic is
the mean over the resampled agent-frames. Agent-frames of one agent are
strongly correlated (overlapping futures, one driver, one source decision), so
resampling agent-frames one by one would understate the interval; resampling
agents treats the agents as the independent units. Every row and difference is
computed on the same resamples, from `seed`, so a report is reproducible. Also
the ratio of a hybrid row's ADE to the lower of the e2e and plan rows' ADE
(those present; the policy is the log header's), with its interval from the
same resamples, and beside it `oracle_ratio`: the mean over the agent-frames of
the lower of the e2e and plan rows' ADE, over the same minimum (both rows
present; None otherwise). A hybrid that publishes, per agent-frame, one of the
two predictions cannot go below it. Fewer than 2 agents: no interval.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from replay.types import FRAME_PERIOD_MS, FUTURE_FRAMES
from service.offline.evaluate import (
    CONFIDENCE,
    DEFAULT_BOOTSTRAP,
    HORIZON,
    REPORT_VERSION,
    SOURCES,
    EvaluationError,
    ScoredFrames,
    TrackScene,
    mean_or_none,
    score_log,
)
from service.offline.live_coverage import format_coverage


def evaluate(
    logs: Sequence[Path],
    tracks: Sequence[TrackScene],
    bad_ade_m: float | None = None,
    *,
    baseline: Path | None = None,
    bootstrap: int = DEFAULT_BOOTSTRAP,
    seed: int = 0,
    stream: int = 1,
) -> dict[str, Any]:
    """The report of several logs of the same track files: `logs`, each log's
    own report (`evaluate_log`); `rows`, one per log over the agent-frames all
    the logs evaluated (`common`); `comparison`, each row's ADE difference to
    the baseline row (the first log unless `baseline`, one of `logs`) and the
    hybrid / min(e2e, plan) ADE ratio, with `bootstrap` resamples of agents from
    `seed` (0: no intervals); `stream`, which stream of a scene replayed more
    than once into a serve run (score_log). Module docstring for the definitions."""
    if bad_ade_m is not None and not (np.isfinite(bad_ade_m) and bad_ade_m > 0):
        raise EvaluationError(f"the bad-prediction threshold must be > 0 m, got {bad_ade_m}")
    if bootstrap < 0:
        raise EvaluationError(f"the number of bootstrap resamples must be >= 0, got {bootstrap}")
    if not logs:
        raise EvaluationError("no decision log given")
    base = 0 if baseline is None else _log_index(logs, baseline)
    reports, scored = zip(*(score_log(p, tracks, bad_ade_m, stream) for p in logs))
    common = scored[0].key
    for other in scored[1:]:
        common = np.intersect1d(common, other.key, assume_unique=True)
    on_common = [_scored_on(s, common) for s in scored]
    warnings: list[str] = []
    if len(logs) > 1 and len(common) == 0:
        warnings.append(
            "no agent-frame is evaluated in all the logs (not runs of the same replay?): "
            "the rows are empty; each log's own numbers are under logs"
        )
    recorded = np.empty(len(common), dtype=[("track", np.int64), ("agent", np.int64)])
    recorded["track"] = common["track"]
    recorded["agent"] = on_common[0].recorded
    agents = np.unique(recorded, return_inverse=True)[1].reshape(-1)
    rows = [_row(r, s) for r, s in zip(reports, on_common)]
    return {
        "version": REPORT_VERSION,
        "horizon_frames": HORIZON,
        "frame_period_ms": FRAME_PERIOD_MS,
        "tracks": [{"file": t.label, "scene": t.name} for t in tracks],
        "common": {
            "agent_frames": int(len(common)),
            "agents": int(agents.max() + 1) if len(agents) else 0,
            "logs": len(logs),
            "key": "track file, wire frame, wire agent id (evaluated in every log)",
        },
        "rows": rows,
        "comparison": _comparison(rows, on_common, agents, base, bootstrap, seed),
        "logs": list(reports),
        "warnings": warnings,
    }


def _log_index(logs: Sequence[Path], baseline: Path) -> int:
    """Which of `logs` is `baseline` (the same path, or the same file)."""
    for i, log in enumerate(logs):
        if Path(log) == Path(baseline):
            return i
    for i, log in enumerate(logs):
        try:
            if Path(log).resolve() == Path(baseline).resolve():
                return i
        except OSError:
            continue
    given = ", ".join(str(p) for p in logs)
    raise EvaluationError(f"the baseline {baseline} is not one of the decision logs ({given})")


def _scored_on(scored: ScoredFrames, common: np.ndarray) -> ScoredFrames:
    """`scored` restricted to the keys `common` (a subset of its keys), in their order."""
    index = np.searchsorted(scored.key, common)
    return scored.take(index)


def _row(report: dict[str, Any], s: ScoredFrames) -> dict[str, Any]:
    """A table row: `report`'s log over the common agent-frames `s`."""
    n = len(s.ade)
    by_source: dict[str, Any] = {}
    for code, name in enumerate(SOURCES):
        on = s.source == code
        by_source[name] = {
            "agent_frames": int(on.sum()),
            "share": float(on.mean()) if n else None,
            "ade_m": mean_or_none(s.ade[on]),
            "fde_m": mean_or_none(s.fde[on]),
        }
    other = s.source == 3
    if other.any():
        by_source["other"] = {"agent_frames": int(other.sum()), "share": float(other.mean())}
    judged = np.isfinite(s.e2e_ade)
    own = report["agent_frames"]["evaluated"]
    return {
        "log": report["file"],
        "policy": report["policy"],
        "complete": report["complete"],
        "agent_frames": n,
        "own_agent_frames": own,
        "dropped_agent_frames": own - n,
        "ade_m": mean_or_none(s.ade),
        "fde_m": mean_or_none(s.fde),
        "by_source": by_source,
        "e2e": {
            "evaluated": int(judged.sum()),
            "ade_m": mean_or_none(s.e2e_ade),
            "fde_m": mean_or_none(s.e2e_fde),
            "bad": int(s.bad.sum()),
            "bad_share": float(s.bad.sum() / judged.sum()) if judged.any() else None,
        },
        "bad_ade_m": report["bad_ade_m"],
        "events_over": "own",  # the next entries: over the log's own frames (module docstring)
        "switches": report["switches"],
        "episodes": report["episodes"],
        "delay_frames": report["delay_frames"],
        "delay_ms": report["delay_ms"],
    }


# ------------------------------------------------------------------ bootstrap


def bootstrap_means(
    agent: np.ndarray,
    values: np.ndarray,
    resamples: int,
    seed: int,
    *,
    cells_per_chunk: int = 4_000_000,
) -> np.ndarray:
    """(resamples, R): the mean over agent-frames of each row of `values` (R, n)
    in bootstrap resamples of whole agents. `agent` (n,) labels the agent of
    each agent-frame; a resample draws as many agents as there are, uniformly
    with replacement (numpy's default_rng(seed)), and the mean of a row is the
    sum of its values over the drawn agents' agent-frames over their count (an
    agent drawn twice counts twice). Resampling agents, not agent-frames: the
    agent-frames of one agent are correlated, and treating them as independent
    would understate the spread. Every row uses the same resamples."""
    values = np.atleast_2d(np.asarray(values, dtype=np.float64))
    labels, inverse = np.unique(np.asarray(agent), return_inverse=True)
    inverse = inverse.reshape(-1)
    n_agents = len(labels)
    if values.shape[1] != len(inverse):
        raise ValueError(f"values {values.shape} and agents {len(inverse)} disagree")
    if n_agents == 0:
        raise ValueError("no agent-frame to resample")
    sums = np.stack([np.bincount(inverse, weights=row, minlength=n_agents) for row in values])
    counts = np.bincount(inverse, minlength=n_agents).astype(np.float64)
    rng = np.random.default_rng(seed)
    out = np.empty((resamples, len(values)))
    step = max(1, cells_per_chunk // n_agents)
    for start in range(0, resamples, step):
        b = min(step, resamples - start)
        drawn = rng.integers(0, n_agents, size=(b, n_agents))
        drawn += n_agents * np.arange(b)[:, None]
        weight = np.bincount(drawn.ravel(), minlength=b * n_agents).reshape(b, n_agents)
        weight_f = weight.astype(np.float64)
        out[start : start + b] = (weight_f @ sums.T) / (weight_f @ counts)[:, None]
    return out


def percentile_interval(replicates: np.ndarray, level: float = CONFIDENCE) -> list[float]:
    """[low, high]: the (1 - level) / 2 and (1 + level) / 2 quantiles."""
    low, high = np.quantile(replicates, [(1 - level) / 2, (1 + level) / 2])
    return [float(low), float(high)]


def _comparison(
    rows: Sequence[dict[str, Any]],
    scored: Sequence[ScoredFrames],
    agents: np.ndarray,
    base: int,
    resamples: int,
    seed: int,
) -> dict[str, Any]:
    """ADE differences to the baseline row and hybrid / min(e2e, plan) ratios
    over the common agent-frames (module docstring)."""
    n_agents = int(agents.max() + 1) if len(agents) else 0
    with_interval = resamples > 0 and n_agents >= 2
    others = [i for i in range(len(rows)) if i != base]
    ade = np.stack([s.ade for s in scored])
    replicates: np.ndarray | None = None
    if with_interval:
        diffs = ade[others] - ade[base]
        replicates = bootstrap_means(agents, np.vstack([ade, diffs]), resamples, seed)
    ade_diff = []
    for k, i in enumerate(others):
        mean = float(np.mean(ade[i] - ade[base])) if len(agents) else None
        interval = None
        if replicates is not None:
            interval = percentile_interval(replicates[:, len(rows) + k])
        ade_diff.append(
            {
                "log": rows[i]["log"],
                "policy": rows[i]["policy"],
                "baseline": rows[base]["log"],
                "mean_m": mean,
                "ci95_m": interval,
            }
        )
    policies = [r["policy"] for r in rows]
    singles = [policies.index(p) for p in ("e2e", "plan") if p in policies]
    ratios = []
    for h, policy in enumerate(policies):
        if policy != "hybrid" or not singles or not len(agents):
            continue
        best = min(singles, key=lambda i: float(ade[i].mean()))
        lowest = float(ade[best].mean())
        # the better of the single policies at every agent-frame: a bound on any
        # hybrid that publishes one of the two predictions (needs both rows)
        oracle = float(ade[singles].min(axis=0).mean()) if len(singles) == 2 else None
        interval = None
        if replicates is not None:
            ratio = replicates[:, h] / replicates[:, singles].min(axis=1)
            interval = percentile_interval(ratio[np.isfinite(ratio)])
        ratios.append(
            {
                "log": rows[h]["log"],
                "against": [rows[i]["log"] for i in singles],
                "lowest": rows[best]["log"],
                "ratio": float(ade[h].mean()) / lowest if lowest > 0 else None,
                "ci95": interval,
                "oracle_ratio": oracle / lowest if oracle is not None and lowest > 0 else None,
            }
        )
    return {
        "baseline": rows[base]["log"],
        "statistic": "mean ADE difference (row - baseline) over the common agent-frames, m",
        "bootstrap": resamples if with_interval else 0,
        "seed": seed,
        "confidence": CONFIDENCE,
        "resampled": "agents: (track file, recorded agent id), all their common agent-frames",
        "agents": n_agents,
        "ade_diff": ade_diff,
        "ade_ratio": ratios,
    }


# ------------------------------------------------------------------ table


def _f(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _signed(value: float | None) -> str:
    return "-" if value is None else f"{value:+.3f}"


def short_labels(paths: list[str]) -> dict[str, str]:
    """Each path by its shortest trailing part that no other path ends in
    (`hybrid/decisions.msgpack` beside `e2e/decisions.msgpack`)."""
    parts = {p: Path(p).parts or (p,) for p in paths}
    depth = dict.fromkeys(paths, 1)
    while True:
        labels = {p: "/".join(parts[p][-depth[p] :]) for p in paths}
        seen: dict[str, list[str]] = {}
        for p, label in labels.items():
            seen.setdefault(label, []).append(p)
        clash = [p for group in seen.values() if len(group) > 1 for p in group]
        deeper = [p for p in clash if depth[p] < len(parts[p])]
        if not deeper:
            return labels
        for p in deeper:
            depth[p] += 1


def format_table(report: dict[str, Any]) -> str:
    """One row per log over the common agent-frames, then the ADE differences
    and ratios, then each log's own numbers (module docstring)."""
    rows = report["rows"]
    label = short_labels(list(dict.fromkeys(str(row["log"]) for row in rows)))
    names = [label[str(row["log"])] for row in rows]
    width = max([len("log"), *(len(n) for n in names)])
    head = (
        f"{'log':<{width}}  {'policy':<6}  {'scored':>8}  {'own':>8}  {'ADE m':>6}  "
        f"{'FDE m':>6}  {'e2e%':>5}  {'plan%':>5}  {'cv%':>5}  {'e2eADE':>6}  {'bad':>5}  "
        f"{'switch':>6}  {'delay p50/p90 fr':>16}  {'missed':>6}  {'false':>5}"
    )
    lines = [head, "-" * len(head)]

    def pct(row: dict[str, Any], source: str) -> str:
        share = row["by_source"][source]["share"]
        return "-" if share is None else f"{100 * share:.1f}"

    for name, row in zip(names, rows):
        d = row["delay_frames"]
        delay = "-" if d["count"] == 0 else f"{d['p50']:.0f}/{d['p90']:.0f}"
        lines.append(
            f"{name:<{width}}  {str(row['policy']):<6}  {row['agent_frames']:>8}  "
            f"{row['own_agent_frames']:>8}  {_f(row['ade_m']):>6}  {_f(row['fde_m']):>6}  "
            f"{pct(row, 'e2e'):>5}  {pct(row, 'plan'):>5}  {pct(row, 'cv'):>5}  "
            f"{_f(row['e2e']['ade_m']):>6}  {row['e2e']['bad']:>5}  "
            f"{row['switches']['to_plan']:>6}  {delay:>16}  "
            f"{row['episodes']['missed']:>6}  {row['switches']['false']:>5}"
        )
    common = report["common"]
    lines.append("")
    lines.append(
        f"scored: the {common['agent_frames']} agent-frames ({common['agents']} agents) "
        + (
            f"that all of the {common['logs']} logs evaluated (same track file, frame and "
            "agent, whole recorded future); own: what each log evaluated alone. "
            if common["logs"] > 1
            else "the log evaluated (whole recorded future). "
        )
        + "Columns ADE m to bad: over the scored agent-frames; switch to false: over each "
        "log's own frames."
    )
    comparison = report["comparison"]
    if comparison["ade_diff"]:
        if comparison["bootstrap"]:
            how = (
                f"{100 * comparison['confidence']:.0f} % interval: bootstrap of "
                f"{comparison['agents']} agents, {comparison['bootstrap']} resamples, "
                f"seed {comparison['seed']}"
            )
        else:
            how = "no interval (--bootstrap 0 or fewer than 2 agents)"
        lines.append(
            f"ADE difference to {label[str(comparison['baseline'])]} over the scored "
            f"agent-frames, m ({how}):"
        )
        for diff in comparison["ade_diff"]:
            ci = diff["ci95_m"]
            interval = "" if ci is None else f"  [{_signed(ci[0])}, {_signed(ci[1])}]"
            lines.append(
                f"  {label[str(diff['log'])]:<{width}}  {_signed(diff['mean_m'])}{interval}"
            )
    for ratio in comparison["ade_ratio"]:
        ci = ratio["ci95"]
        interval = "" if ci is None else f" [{ci[0]:.3f}, {ci[1]:.3f}]"
        against = ", ".join(label[str(p)] for p in ratio["against"])
        lines.append(
            f"ADE {label[str(ratio['log'])]} / min({against}) = "
            f"{_f(ratio['ratio'], 3)}{interval} (lowest: {label[str(ratio['lowest'])]})"
        )
        if ratio["oracle_ratio"] is not None:
            lines.append(
                f"  the better of {against} at every agent-frame / min({against}) = "
                f"{_f(ratio['oracle_ratio'], 3)}: the least a hybrid publishing one of them reaches"
            )
    lines.append("")
    for name, log in zip(names, report["logs"]):
        af = log["agent_frames"]
        d = log["delay_ms"]
        lines.append(
            f"{name}: bad = e2e ADE > {log['bad_ade_m']:.2f} m ({log['bad_ade_from']}); "
            f"own: {af['evaluated']} of {af['joined']} agent-frames evaluated "
            f"({af['excluded_incomplete_future']} without a whole recorded future), "
            f"ADE {_f(log['ade_m'])} m; "
            f"episodes {log['episodes']['count']}: {log['episodes']['switched']} switched, "
            f"{log['episodes']['missed']} missed, {log['episodes']['open_at_end']} open; "
            f"delay ms p50 {_f(d['p50'], 0)} p90 {_f(d['p90'], 0)} max {_f(d['max'], 0)}; "
            f"switches true {log['switches']['true']} false {log['switches']['false']} "
            f"unjudged {log['switches']['unjudged']}"
            + ("" if log["complete"] else " [incomplete log]")
        )
        visible = log["bad_e2e_visible"]
        to_error, outside = visible["steps_to_error"], visible["steps_outside_2_sigma"]
        if to_error["count"]:
            lines.append(
                f"  bad e2e predictions ({to_error['count']}): error over "
                f"{visible['error_over_m']:g} m from step p50 {_f(to_error['p50'], 0)}, "
                "outside the published 2-sigma region from step p50 "
                f"{_f(outside['p50'], 0)} ({outside['count']} published from e2e; step "
                f"{FUTURE_FRAMES + 1}: not within the horizon)"
            )
        pending = log["pending_plan"]
        if pending["agent_frames"]:
            lines.append(
                f"  waiting for a plan: {pending['agent_frames']} agent-frames "
                f"({100 * pending['share']:.2f} %) published from e2e after a switch, ADE "
                f"{_f(pending['ade_m'])} m; the first plans after them "
                f"{_f(pending['first_plan_ade_m'])} m"
            )
        modes = log["modes"]
        if modes["agent_frames"]:
            lines.append(
                f"  modes (other ways the agent may take): {modes['agent_frames']} agent-frames "
                f"had them, ADE {_f(modes['ade_m'])} m published, "
                f"{_f(modes['nearest_ade_m'])} m the nearest of it and its modes"
            )
        lines += [f"  {line}" for line in format_coverage(log["coverage"])]
    return "\n".join(lines)
