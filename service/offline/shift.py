"""`hybrid-predict shift`: the live hybrid against both predictors, under shift.

Each stream is replayed three times through `serve` (service.offline.live: its
own process, loopback Zenoh, ground truth), once per policy -- hybrid, e2e
only, plan only; the three services start together and are replayed one after
another -- and the three decision logs are scored together by
service.offline.comparison.evaluate over the agent-frames all three evaluated
(the same track file, wire frame and agent, with a whole recorded future).
`cv_baseline` adds a fourth run per stream, the Kalman filter alone (`serve
--policy cv`): the hybrid's fallback blends the filter in (service.plan_blend),
so it is the baseline that says what the blend owes to the filter; its ADE
and hybrid / cv are reported beside the targets, which stay the issue's.

Streams (`STREAMS`; every generated one is the scenario of each of `seeds`,
`minutes` of arrivals, seeds none of the models' training runs of that map
used; several seeds are scenes of one run per policy, scored together):

    stream                models                            replayed
    in_distribution       --models (the training maps)      the roundabout
    new_map_merge         roundabout only                   the merge
    new_map_intersection  roundabout only                   the intersection
    noise                 --models                          the roundabout, noise (0.5, 0.1) m
    held_out_exits        roundabout, targets of one exit   the roundabout (experiment I:
                                                            3 of its 4 exits unseen)
    recording             --models                          --recording FILE (--map), if given

The roundabout-only model sets are trained on first use on the quick data's
roundabout runs (service.offline.training.TrainingData) and cached under WORK.
No real recording ships with the project; `held_out_exits` is the honest
stand-in for "a recording the models never saw" (routes never driven in
training), and `recording` scores a real one when it is given.

Targets (the issue's), per stream, from the hybrid row: on a shifted stream
hybrid ADE <= 0.9 x min(e2e, plan); in distribution hybrid ADE <= 1.03 x e2e;
on every stream switch delay p50 <= 0.5 s (service.offline.evaluate's episodes:
first bad e2e prediction -> switch) at a false-switch share <= 10 % (false /
judged switches). The `all` line pools the hybrid logs' episodes and switches.
OUT/shift.json holds every row, target, run and the full reports.

Runs. By default each stream has serve runs of its own (OUT/STREAM/POLICY/):
nothing else loads the service while it is measured. `side_by_side` replays
the streams served by the same models together, as scenes of one serve run
(OUT/STREAM+STREAM/POLICY/; each stream is still scored on its own scene):
fewer service starts, but more load per frame, and a plan-only service then
plans every agent of both scenes and falls behind (on two cores its ADE rose
from about 1.0 to 2.9 m in distribution, 2.3 to 4.8 m under noise), which
flatters the hybrid: a quick look, not a measurement.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, TextIO

import numpy as np

from replay.files import atomic_write_text
from replay.synth.dataset import RunFiles
from replay.types import FRAME_PERIOD_MS
from service.console import Console
from service.offline.in_process import run_all_in_process
from service.offline.live import LiveRun, LiveStream, run_lives
from service.offline.training import TrainingData
from service.policy import Policy

STREAMS: Final = (
    "in_distribution",
    "new_map_merge",
    "new_map_intersection",
    "noise",
    "held_out_exits",
)
RECORDING: Final = "recording"
POLICIES: Final = (Policy.HYBRID, Policy.E2E, Policy.PLAN)
SHIFTED_RATIO_TARGET: Final = 0.9  # hybrid / min(e2e, plan)
IN_DISTRIBUTION_RATIO_TARGET: Final = 1.03  # hybrid / e2e
DELAY_P50_TARGET_S: Final = 0.5
FALSE_SHARE_TARGET: Final = 0.10
NOISE_M: Final = (0.5, 0.1)  # experiment III's (replay.splits.NOISE_MEAN_M, NOISE_STD_M)


@dataclass(frozen=True)
class ShiftConfig:
    out_dir: Path = Path("runs/shift")
    models_dir: Path = Path("runs/service-models")
    work_dir: Path = Path("runs")
    new_map_models_dir: Path | None = None  # None: WORK/service-models-roundabout
    exit_models_dir: Path | None = None  # None: WORK/service-models-roundabout-exit-EXIT
    streams: tuple[str, ...] = STREAMS
    minutes: float = 1.0
    speed: float = 2.0
    seeds: tuple[int, ...] = (7,)
    noise: tuple[float, float] = NOISE_M
    train_exit: str = "east"
    recording: Path | None = None
    recording_map: Path | None = None
    bootstrap: int = 1000
    side_by_side: bool = False  # streams of the same models in one serve run (`groups`)
    rerun: bool = False  # every run writes a Rerun recording (the same load on each policy)
    cv_baseline: bool = False  # a fourth run per stream: the Kalman filter alone (--policy cv)
    in_process: bool = False  # the pipeline in this process (service.offline.in_process)
    route_priors: tuple[Path, ...] = ()  # every run's serve --route-prior (replay.routes.prior)

    def __post_init__(self) -> None:
        known = (*STREAMS, RECORDING)
        unknown = [s for s in self.streams if s not in known]
        if unknown or not self.streams or len(set(self.streams)) != len(self.streams):
            raise ValueError(f"streams {list(self.streams)}: name each once, of {', '.join(known)}")
        if (RECORDING in self.streams) != (self.recording is not None):
            raise ValueError(f"the {RECORDING!r} stream and a recording file go together")
        if self.recording_map is not None and self.recording is None:
            raise ValueError("a recording's map needs the recording")
        if not (np.isfinite(self.minutes) and self.minutes > 0):
            raise ValueError(f"minutes must be > 0, got {self.minutes:g}")
        if not self.seeds or min(self.seeds) < 0 or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds {list(self.seeds)}: give distinct seeds >= 0")
        if len(self.seeds) > 1 and not self.in_process:
            raise ValueError(
                "several seeds need in_process: live, their scenes would be replayed side "
                "by side into one serve run, loading it as no single stream does"
            )
        if self.bootstrap < 0:
            raise ValueError(f"bootstrap resamples must be >= 0, got {self.bootstrap}")
        if self.in_process and self.rerun:
            raise ValueError("a run in process writes no Rerun recording: drop one")


@dataclass(frozen=True)
class Stream:
    """One stream to replay: what it is, its file and the models that serve it."""

    name: str
    what: str
    shifted: bool
    models_dir: Path
    data: TrainingData | None  # what the models must be trained on (None: --models as given)
    lives: tuple[LiveStream, ...]  # one scene per seed (a recording: itself)
    map_name: str | None = None  # generated on this built-in map, else a given file


def plan_streams(config: ShiftConfig) -> list[Stream]:
    """The config's streams (module docstring), files not generated yet."""
    work = config.work_dir
    default = (config.models_dir, None)
    new_map = (
        config.new_map_models_dir or work / "service-models-roundabout",
        TrainingData(("roundabout",)),
    )
    one_exit = (
        config.exit_models_dir or work / f"service-models-roundabout-exit-{config.train_exit}",
        TrainingData(("roundabout",), config.train_exit),
    )
    noise = f"noise {config.noise[0]:g},{config.noise[1]:g} m"
    generated = {  # name: map, (models, training data), noise, shifted, what
        "in_distribution": ("roundabout", default, None, False, "roundabout"),
        "new_map_merge": ("merge", new_map, None, True, "merge, roundabout-only models"),
        "new_map_intersection": (
            "intersection", new_map, None, True, "intersection, roundabout-only models"
        ),
        "noise": ("roundabout", default, config.noise, True, f"roundabout, {noise}"),
        "held_out_exits": (
            "roundabout", one_exit, None, True,
            f"roundabout, models of the targets leaving by {config.train_exit} only",
        ),
    }  # fmt: skip
    streams = []
    for name in config.streams:
        if name == RECORDING:
            assert config.recording is not None  # ShiftConfig checks it
            live = LiveStream(config.recording, RECORDING, config.recording_map)
            what = f"{config.recording.name}, never seen"
            streams.append(Stream(name, what, True, config.models_dir, None, (live,)))
            continue
        map_name, (models_dir, data), stream_noise, shifted, what = generated[name]
        lives = tuple(
            LiveStream(
                RunFiles.of(scenes_dir(config), map_name, seed).tracks,
                f"{name}-{seed}".replace("_", "-"),
                noise=stream_noise,
                noise_seed=seed,
            )
            for seed in config.seeds
        )
        seeds = ", ".join(str(seed) for seed in config.seeds)
        what = f"{what}, seed{'s' if len(config.seeds) > 1 else ''} {seeds}"
        streams.append(Stream(name, what, shifted, models_dir, data, lives, map_name))
    return streams


def scenes_dir(config: ShiftConfig) -> Path:
    """Where the generated scenarios lie (replay.synth.dataset.RunFiles under it)."""
    return config.out_dir / "scenes" / f"{config.minutes:g}min"


def training_runs(stream: Stream, config: ShiftConfig, console: Console) -> set[tuple[str, int]]:
    """Make the stream's models exist (trained on first use); the (map, seed)
    runs of the generated data they were trained on."""
    from replay.synth.dataset import PRESETS
    from service.offline.first_use import ensure_models
    from service.offline.training import made_from

    models = ensure_models(stream.models_dir, config.work_dir, log=console, data=stream.data)
    preset = str(models.manifest.get("recipe", {}).get("preset", "quick"))
    maps = made_from(models.manifest).maps
    return {
        (c.map_name, c.seed) for c in PRESETS.get(preset, ()) if maps is None or c.map_name in maps
    }


def ensure_scenario(
    stream: Stream, config: ShiftConfig, trained: set[tuple[str, int]], console: Console
) -> None:
    """Generate the stream's scenarios unless on disk; ValueError when one is
    one of the `trained` runs (map, seed) of its models."""
    from replay.synth.dataset import generate
    from replay.synth.scenario import ScenarioConfig

    if stream.map_name is None:
        return
    for seed in config.seeds:
        if (stream.map_name, seed) in trained:
            raise ValueError(
                f"seed {seed}: the {stream.map_name} run of that seed is in the "
                f"training data of {stream.models_dir}; pick another seed"
            )
    for seed in config.seeds:
        if not RunFiles.of(scenes_dir(config), stream.map_name, seed).complete():
            console.say(f"generating the {stream.map_name}, seed {seed}, {config.minutes:g} min")
            generate(ScenarioConfig(stream.map_name, config.minutes, seed), scenes_dir(config))


def score(stream: Stream, logs: dict[Policy, Path], bootstrap: int, seed: int) -> dict[str, Any]:
    """The stream's row: the three logs over their common agent-frames, and the
    targets (module docstring)."""
    from service.offline.comparison import evaluate
    from service.offline.evaluate import load_track_scene

    tracks = [load_track_scene(live.tracks, live.scene) for live in stream.lives]
    ordered = list(logs.values())
    report = evaluate(
        ordered, tracks, None, baseline=logs[Policy.E2E], bootstrap=bootstrap, seed=seed
    )
    rows = {Policy(r["policy"]): r for r in report["rows"]}
    ade = {p.value: rows[p]["ade_m"] for p in logs}
    hybrid = rows[Policy.HYBRID]
    ratio = report["comparison"]["ade_ratio"][0] if report["comparison"]["ade_ratio"] else {}
    over_e2e = _ratio(ade["hybrid"], ade["e2e"])
    over_cv = _ratio(ade["hybrid"], ade["cv"]) if "cv" in ade else None
    over_min = ratio.get("ratio")
    delay_s = _seconds(hybrid["delay_frames"]["p50"])
    false_share = _false_share(hybrid["switches"])
    ade_target = (
        _target(over_min, SHIFTED_RATIO_TARGET, "hybrid / min(e2e, plan)")
        if stream.shifted
        else _target(over_e2e, IN_DISTRIBUTION_RATIO_TARGET, "hybrid / e2e")
    )
    return {
        "stream": stream.name,
        "what": stream.what,
        "shifted": stream.shifted,
        "models": str(stream.models_dir),
        "tracks": [str(live.tracks) for live in stream.lives],
        "scenes": [live.scene for live in stream.lives],
        "noise_m": stream.lives[0].noise,
        "ade_m": ade,
        "agent_frames": report["common"]["agent_frames"],
        "agents": report["common"]["agents"],
        "hybrid_over_min": over_min,
        "hybrid_over_min_ci95": ratio.get("ci95"),
        "oracle_over_min": ratio.get("oracle_ratio"),
        "hybrid_over_e2e": over_e2e,
        "hybrid_over_cv": over_cv,
        "switch_delay_p50_s": delay_s,
        "switches": hybrid["switches"],
        "episodes": hybrid["episodes"],
        "false_switch_share": false_share,
        "targets": {
            "ade": ade_target,
            "switch_delay_p50": _target(delay_s, DELAY_P50_TARGET_S, "switch delay p50 s"),
            "false_switch_share": _target(false_share, FALSE_SHARE_TARGET, "false switches"),
        },
        "report": report,
    }


def pooled(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The switch targets over every stream's hybrid log: all its episodes and switches."""
    delays: list[float] = []
    counts = {"true": 0, "false": 0, "unjudged": 0}
    for row in rows:
        log = next(r for r in row["report"]["logs"] if r["policy"] == Policy.HYBRID.value)
        delays += [e["delay_frames"] for e in log["episode_list"] if e["outcome"] == "switched"]
        for verdict in counts:
            counts[verdict] += log["switches"][verdict]
    delay_s = _seconds(float(np.median(delays)) if delays else None)
    false_share = _false_share(counts)
    return {
        "switched_episodes": len(delays),
        "switches": counts,
        "switch_delay_p50_s": delay_s,
        "false_switch_share": false_share,
        "targets": {
            "switch_delay_p50": _target(delay_s, DELAY_P50_TARGET_S, "switch delay p50 s"),
            "false_switch_share": _target(false_share, FALSE_SHARE_TARGET, "false switches"),
        },
    }


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def _seconds(frames: float | None) -> float | None:
    return None if frames is None else frames * FRAME_PERIOD_MS / 1000


def _false_share(switches: dict[str, int]) -> float | None:
    judged = switches["true"] + switches["false"]
    return switches["false"] / judged if judged else None


def _target(value: float | None, at_most: float, what: str) -> dict[str, Any]:
    """A target `what <= at_most`; met None where the value is undefined (no
    episode, no judged switch)."""
    return {
        "what": f"{what} <= {at_most:g}",
        "value": value,
        "met": None if value is None else value <= at_most,
    }


def groups(streams: Sequence[Stream], side_by_side: bool) -> list[list[Stream]]:
    """The streams each serve run replays: one each, or side by side those
    served by the same models (in the order given)."""
    if not side_by_side:
        return [[stream] for stream in streams]
    by_models: dict[Path, list[Stream]] = {}
    for stream in streams:
        by_models.setdefault(stream.models_dir, []).append(stream)
    return list(by_models.values())


def run_shift(config: ShiftConfig, log: TextIO | Console | None = sys.stderr) -> dict[str, Any]:
    """Every stream through the three policies (four with cv_baseline), scored
    (module docstring);
    writes OUT/shift.json atomically and returns what it holds."""
    console = Console.of(log, "shift")
    streams = plan_streams(config)
    trained: dict[Path, set[tuple[str, int]]] = {}
    for stream in streams:
        if stream.models_dir not in trained:
            trained[stream.models_dir] = training_runs(stream, config, console)
        ensure_scenario(stream, config, trained[stream.models_dir], console)
    (config.out_dir / "shift.json").unlink(missing_ok=True)
    rows: list[dict[str, Any]] = []
    runs: dict[str, dict[str, Any]] = {}
    policies = POLICIES + ((Policy.CV,) if config.cv_baseline else ())
    runner = run_all_in_process if config.in_process else run_lives
    for group in groups(streams, config.side_by_side):
        name = "+".join(s.name for s in group)
        lives = runner(
            [
                LiveRun(
                    group[0].models_dir,
                    tuple(live for s in group for live in s.lives),
                    config.out_dir / name / policy.value,
                    policy,
                    config.speed,
                    rerun=config.rerun,
                    route_priors=config.route_priors,
                )
                for policy in policies
            ],
            console,
        )
        logs = {policy: live.decisions for policy, live in zip(policies, lives, strict=True)}
        runs[name] = {p.value: live.to_json() for p, live in zip(policies, lives, strict=True)}
        for stream in group:
            row = score(stream, logs, config.bootstrap, config.seeds[0])
            rows.append(row | {"runs": name})
            console.say(f"{stream.name}: {format_row(rows[-1])}")
    result = {
        "config": {
            "minutes": config.minutes,
            "speed": config.speed,
            "seeds": list(config.seeds),
            "noise_m": list(config.noise),
            "train_exit": config.train_exit,
            "side_by_side": config.side_by_side,
            "bootstrap": config.bootstrap,
            "cv_baseline": config.cv_baseline,
            "in_process": config.in_process,
            "route_priors": [str(p) for p in config.route_priors],
        },
        "rows": rows,
        "all": pooled(rows),
        "runs": runs,
        "seconds": round(console.elapsed_s(), 1),
    }
    config.out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(
        config.out_dir / "shift.json", json.dumps(result, indent=1, default=float) + "\n"
    )
    return result


# ------------------------------------------------------------------ table


def _f(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _verdict(target: dict[str, Any]) -> str:
    return {True: "met", False: "NOT met", None: "n/a"}[target["met"]]


def format_row(row: dict[str, Any]) -> str:
    ade = row["ade_m"]
    cv = f" cv {_f(ade['cv'])}" if "cv" in ade else ""
    return (
        f"ADE m hybrid {_f(ade['hybrid'])} e2e {_f(ade['e2e'])} plan {_f(ade['plan'])}{cv} "
        f"over {row['agent_frames']} agent-frames; {row['targets']['ade']['what']}: "
        f"{_f(row['targets']['ade']['value'])} {_verdict(row['targets']['ade'])}"
    )


def format_table(result: dict[str, Any]) -> str:
    """One line per stream, each against the issue's targets, then the pooled switches."""
    with_cv = any("cv" in row["ade_m"] for row in result["rows"])
    head = (
        "| stream | hybrid ADE m | e2e ADE m | plan ADE m | agent-frames | hybrid / min(e2e, plan) "
        "| oracle / min | hybrid / e2e | ADE target | switch delay p50 s | false switches |"
    )
    if with_cv:
        head += " cv ADE m | hybrid / cv |"
    lines = [head, "| " + " | ".join(["---"] * (13 if with_cv else 11)) + " |"]
    for row in result["rows"]:
        ade, targets = row["ade_m"], row["targets"]
        ci = row["hybrid_over_min_ci95"]
        interval = "" if ci is None else f" [{ci[0]:.2f}, {ci[1]:.2f}]"
        over_min = f"{_f(row['hybrid_over_min'])}{interval}"
        over_e2e = _f(row["hybrid_over_e2e"])
        share = row["false_switch_share"]
        lines.append(
            f"| {row['stream']} | {_f(ade['hybrid'])} | {_f(ade['e2e'])} | {_f(ade['plan'])} "
            f"| {row['agent_frames']} | {over_min} | {_f(row['oracle_over_min'])} | {over_e2e} "
            f"| {targets['ade']['what']}: {_verdict(targets['ade'])} "
            f"| {_f(row['switch_delay_p50_s'], 1)} ({_verdict(targets['switch_delay_p50'])}) "
            f"| {_share(share)} of {row['switches']['true'] + row['switches']['false']} "
            f"({_verdict(targets['false_switch_share'])}) |"
        )
        if with_cv:
            lines[-1] += f" {_f(ade.get('cv'))} | {_f(row.get('hybrid_over_cv'))} |"
    pool = result["all"]
    sw = pool["switches"]
    lines.append(
        f"| all (pooled hybrid logs) | | | | | | | | "
        f"| {_f(pool['switch_delay_p50_s'], 1)} ({_verdict(pool['targets']['switch_delay_p50'])}) "
        f"| {_share(pool['false_switch_share'])} of {sw['true'] + sw['false']} "
        f"({_verdict(pool['targets']['false_switch_share'])}) |"
    )
    if with_cv:
        lines[-1] += " | |"
    lines.append("")
    lines.append(
        f"targets: shifted streams hybrid <= {SHIFTED_RATIO_TARGET:g} x min(e2e, plan), in "
        f"distribution hybrid <= {IN_DISTRIBUTION_RATIO_TARGET:g} x e2e; switch delay p50 <= "
        f"{DELAY_P50_TARGET_S:g} s at <= {100 * FALSE_SHARE_TARGET:.0f} % false switches (of the "
        "judged ones). ADE over the agent-frames all runs of a stream evaluated; "
        "[95 % bootstrap interval over agents]; oracle: the better of e2e and plan only at "
        "every agent-frame (no hybrid that publishes one of them goes below it); switches "
        "over the hybrid run's own frames."
    )
    return "\n".join(lines)


def _share(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.0f} %"
