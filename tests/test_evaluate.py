"""`hybrid-predict evaluate` on decision logs written by the real pipeline.

A short generated merge recording (one agent teleported sideways mid-track, so
its e2e predictions fail and the hybrid policy switches it) is run through
service.pipeline.Pipeline in process, frame by frame as `hybrid-predict replay
FILE` publishes it, and logged with the daemon's own record builder
(service.decision_log.frame_record) under the hybrid, e2e and plan policies.
Expected numbers are computed here, independently, from the pipeline's outputs
and the track arrays. Runs that skipped different frames (as the service does
under load) are made by dropping frame records from these logs; the rows over
the common agent-frames and the bootstrap of the ADE differences are checked
against sets and means computed here.
"""

from __future__ import annotations

import functools
import json
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replay.interaction import write_recording
from replay.sources import load_source, load_sources
from replay.stream.scene import ReplayScene, scene_from_source
from replay.stream.wire import ObsFrame, encode_array
from replay.synth.dataset import generate
from replay.synth.scenario import ScenarioConfig
from replay.types import FUTURE_FRAMES, AgentKey, AgentType, Recording, Track, TrackFormat
from service.cli import main
from service.decision_log import DecisionLog, frame_record, read_decision_log
from service.models import ServiceModels, load_models
from service.offline.comparison import bootstrap_means, evaluate, format_table, percentile_interval
from service.offline.evaluate import EvaluationError, evaluate_log, load_track_scene, score_log
from service.pipeline import FrameResult, Pipeline, PipelineConfig
from service.policy import Policy, SwitchingConfig

WINDOW_FRAMES = 130  # frames of the generated file kept
JUMP_M = 8.0  # sideways teleport: under the track store's reused-id limit (11 m a frame)
PLAN_FRAMES = 30  # the plan-only run covers the start of the file (the planner is slow)


@dataclass
class Run:
    policy: str
    log: Path
    frames: list[tuple[ObsFrame, FrameResult]]


@dataclass
class World:
    track_file: Path
    scene: ReplayScene
    tracks: dict[int, Track]  # by wire id (= track id in a generated file)
    jumped: int
    jump_frame: int
    threshold_m: float
    runs: dict[str, Run]


def _truncate_and_jump(track_file: Path) -> tuple[int, int]:
    """Keep the first WINDOW_FRAMES frames; teleport the longest track sideways
    25 frames after it appears (frames at and after the jump shifted)."""
    recording = load_source(track_file).recording
    first = min(t.first_frame for t in recording.tracks)
    tracks = []
    for t in recording.tracks:
        keep = t.frame_ids < first + WINDOW_FRAMES
        if keep.sum() >= 2:
            tracks.append(
                replace(
                    t,
                    frame_ids=t.frame_ids[keep],
                    timestamp_ms=t.timestamp_ms[keep],
                    xy_m=t.xy_m[keep],
                    velocity_mps=t.velocity_mps[keep],
                    heading_rad=None if t.heading_rad is None else t.heading_rad[keep],
                )
            )
    victim = max(range(len(tracks)), key=lambda k: len(tracks[k]))
    t = tracks[victim]
    assert len(t) >= 80, "the scenario needs one long track"
    k = 25
    v = t.velocity_mps[k] / np.hypot(*t.velocity_mps[k])
    xy = t.xy_m.copy()
    xy[k:] += JUMP_M * np.array([-v[1], v[0]])
    tracks[victim] = replace(t, xy_m=xy)
    write_recording(replace(recording, tracks=tuple(tracks)), track_file)
    return t.key.track_id, int(t.frame_ids[k])


def _run(models: ServiceModels, scene: ReplayScene, policy: str, log: Path, frames: int) -> Run:
    """What the daemon does per frame (service.daemon.Service), without Zenoh."""
    detector = models.detectors["cusum"]
    pipeline = Pipeline(
        models.lstm, models.planner, detector, PipelineConfig(SwitchingConfig(Policy(policy)))
    )
    pipeline.set_map(scene.name, scene.road_map)
    header = {
        "instance": "test",
        "policy": policy,
        "detector": "cusum",
        "threshold": detector.threshold,
        "models": models.manifest,
    }
    decisions = DecisionLog(log, header)
    out = []
    for index in range(min(frames, len(scene))):
        obs = scene.obs(0, index)
        result = pipeline.process(obs)
        decisions.frame(frame_record(obs, result, result.pred_frame(), 0))
        out.append((obs, result))
    decisions.close({"frames_predicted": len(out)})
    return Run(policy, log, out)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory, service_models_dir: Path) -> World:
    root = tmp_path_factory.mktemp("evaluate")
    summary = generate(ScenarioConfig("merge", 0.3, 7, warmup_s=20.0), root / "data")
    track_file = summary.files.tracks
    jumped, jump_frame = _truncate_and_jump(track_file)
    scene = scene_from_source(load_source(track_file), track_file.stem)  # as `replay` names it
    models = load_models(service_models_dir)
    runs = {
        "hybrid": _run(models, scene, "hybrid", root / "hybrid.log", WINDOW_FRAMES),
        "e2e": _run(models, scene, "e2e", root / "e2e.log", WINDOW_FRAMES),
        "plan": _run(models, scene, "plan", root / "plan.log", PLAN_FRAMES),
    }
    tracks = {t.key.track_id: t for t in load_source(track_file).recording.tracks}
    threshold = float(models.manifest["switch_threshold_m"])
    return World(track_file, scene, tracks, jumped, jump_frame, threshold, runs)


def _future(track: Track, frame: int) -> np.ndarray | None:
    """The recorded next FUTURE_FRAMES positions, None unless all recorded."""
    wanted = frame + np.arange(1, FUTURE_FRAMES + 1)
    rows = np.searchsorted(track.frame_ids, wanted)
    if rows[-1] >= len(track) or not np.array_equal(track.frame_ids[rows], wanted):
        return None
    return track.xy_m[rows]


def _ade(mean: np.ndarray, future: np.ndarray) -> float:
    return float(np.hypot(*(np.asarray(mean, np.float64) - future).T).mean())


def _tracks(world: World) -> list[Any]:
    return [load_track_scene(world.track_file, world.track_file.stem)]


# ----------------------------------------------------------------------------- numbers


def _record(
    scene: str,
    frame: int,
    ids: list[int],
    sources: list[str],
    mean: np.ndarray,
    std: np.ndarray | None = None,
    e2e_ids: list[int] | None = None,
    e2e_mean: np.ndarray | None = None,
) -> dict[str, Any]:
    """A frame record of a hand-written decision log (service.decision_log)."""
    record = {
        "scene": scene,
        "frame": frame,
        "ids": ids,
        "source": sources,
        "mean": encode_array(mean.astype(np.float32)),
        "e2e_ids": e2e_ids or [],
        "e2e_mean": encode_array(
            (np.zeros((0, FUTURE_FRAMES, 2)) if e2e_mean is None else e2e_mean).astype(np.float32)
        ),
        "switches": [],
    }
    if std is not None:
        record["std"] = encode_array(std.astype(np.float32))
    return record


def test_e2e_only_ade_is_the_pipelines_e2e_ade_against_the_recording(world: World) -> None:
    report = evaluate_log(world.runs["e2e"].log, _tracks(world))
    published, e2e, excluded, total = [], [], 0, 0
    for obs, result in world.runs["e2e"].frames:
        for i, agent in enumerate(obs.ids):
            total += 1
            future = _future(world.tracks[agent], obs.frame)
            if future is None:
                excluded += 1
                continue
            published.append(_ade(result.mean_xy_m[i], future))
            if result.sources[i] == "e2e":
                e2e.append(_ade(result.e2e_mean_xy_m[i], future))
    assert e2e and excluded > 0
    assert report["policy"] == "e2e" and report["complete"]
    assert report["agent_frames"] == {
        "logged": total,
        "joined": total,
        "not_in_recording": 0,
        "evaluated": total - excluded,
        "excluded_incomplete_future": excluded,
    }
    assert report["ade_m"] == pytest.approx(np.mean(published), rel=1e-5)
    assert report["by_source"]["e2e"]["ade_m"] == pytest.approx(np.mean(e2e), rel=1e-5)
    assert report["e2e"]["ade_m"] == pytest.approx(np.mean(e2e), rel=1e-5)
    assert report["by_source"]["plan"]["agent_frames"] == 0
    shares = [report["by_source"][s]["share"] for s in ("e2e", "plan", "cv")]
    assert sum(shares) == pytest.approx(1.0)
    assert report["switches"]["to_plan"] == 0 and report["episodes"]["switched"] == 0
    bad = sum(a > world.threshold_m for a in e2e)
    assert report["e2e"]["bad"] == bad > 0  # the teleported agent at least
    assert report["bad_ade_m"] == world.threshold_m


def test_the_hybrid_log_gives_the_same_e2e_numbers_and_catches_the_jump(world: World) -> None:
    hybrid = evaluate_log(world.runs["hybrid"].log, _tracks(world))
    e2e_only = evaluate_log(world.runs["e2e"].log, _tracks(world))
    # The e2e predictions do not depend on the policy: the hybrid log's e2e rows
    # (published mean on e2e, e2e_mean elsewhere) rebuild the same numbers.
    assert hybrid["e2e"]["evaluated"] == e2e_only["e2e"]["evaluated"]
    assert hybrid["e2e"]["ade_m"] == pytest.approx(e2e_only["e2e"]["ade_m"], rel=1e-6)
    assert hybrid["e2e"]["bad"] == e2e_only["e2e"]["bad"]
    assert sum(hybrid["by_source"][s]["share"] for s in ("e2e", "plan", "cv")) == pytest.approx(1)
    assert hybrid["by_source"]["plan"]["agent_frames"] > 0

    # Independently: the teleported agent's first bad e2e prediction while on e2e,
    # and the pipeline's switch of it.
    agent, f0, switch = world.jumped, None, None
    for obs, result in world.runs["hybrid"].frames:
        if agent not in obs.ids:
            continue
        i = obs.ids.index(agent)
        if switch is None and any(
            s.agent_id == agent and s.to_source == "plan" for s in result.switches
        ):
            if f0 is not None:
                switch = obs.frame
        future = _future(world.tracks[agent], obs.frame)
        if f0 is None and result.sources[i] == "e2e" and future is not None:
            if _ade(result.e2e_mean_xy_m[i], future) > world.threshold_m:
                f0 = obs.frame
    assert f0 is not None and f0 < world.jump_frame
    assert switch is not None and world.jump_frame <= switch <= world.jump_frame + 3
    mine = [e for e in hybrid["episode_list"] if e["agent"] == agent]
    assert mine[0]["first_bad_frame"] == f0
    assert mine[0]["outcome"] == "switched" and mine[0]["switch_frame"] == switch
    assert mine[0]["delay_frames"] == switch - f0
    delays = [e["delay_frames"] for e in hybrid["episode_list"] if e["outcome"] == "switched"]
    assert hybrid["delay_frames"]["count"] == len(delays)
    assert hybrid["delay_frames"]["max"] == max(delays)
    assert hybrid["delay_ms"]["p50"] == pytest.approx(100 * np.median(delays))
    verdict = [s for s in hybrid["switch_list"] if s["agent"] == agent and s["frame"] == switch]
    assert verdict[0]["verdict"] == "true"
    # Under e2e only the same episode is never switched.
    lost = [e for e in e2e_only["episode_list"] if e["agent"] == agent]
    assert lost[0]["first_bad_frame"] == f0 and lost[0]["outcome"] == "missed"


def _one_agent(agent: int, frame: int, source: str, mean: np.ndarray, e2e_mean: np.ndarray) -> dict:
    """A hand-written frame record of one agent (one log scene, one track file:
    paired), its e2e mean logged where it is published from another source."""
    other = source != "e2e"
    return {
        "scene": "anything",
        "frame": frame,
        "ids": [agent],
        "source": [source],
        "mean": encode_array(mean[None]),
        "e2e_ids": [agent] if other else [],
        "e2e_mean": encode_array(e2e_mean[None] if other else np.zeros((0, 30, 2))),
        "switches": [],
    }


def test_episode_delay_and_false_switch_definitions(world: World, tmp_path: Path) -> None:
    """A log written by hand around one recorded agent: truth + offsets make its
    e2e predictions good or bad at chosen frames."""
    agent = world.jumped
    track = world.tracks[agent]
    start = int(track.frame_ids[0])
    end = int(track.frame_ids[-1]) - FUTURE_FRAMES  # the last frame with a whole future
    assert end - start >= 90
    plan: dict[int, str] = {}
    bad_at = {start + 2, start + 3}  # episode 1: switched 4 frames later
    plan.update({f: "plan" for f in range(start + 6, start + 10)})  # switch at +6: true
    plan.update({f: "plan" for f in range(start + 38, start + 40)})  # switch at +38: false
    bad_at |= {start + 42}  # episode 2: never switched, closes at +73: missed
    bad_at |= {end - 10}  # episode 3: the log ends before its horizon: open
    log = tmp_path / "hand.log"
    decisions = DecisionLog(log, {"policy": "hybrid", "models": {"switch_threshold_m": 1.0}})
    previous = "e2e"
    for f in range(start, end + 1):
        future = _future(track, f)
        assert future is not None
        mean = future + (3.0 if f in bad_at else 0.1)
        source = plan.get(f, "e2e")
        switches = [[agent, "plan", 9.0, 3]] if source == "plan" != previous else []
        decisions.frame(_one_agent(agent, f, source, mean, future + 0.1) | {"switches": switches})
        previous = source
    decisions.close()
    report = evaluate_log(log, _tracks(world))
    episodes = [
        (e["first_bad_frame"] - start, e["outcome"], e["delay_frames"])
        for e in report["episode_list"]
    ]
    assert episodes == [(2, "switched", 4), (42, "missed", None), (end - 10 - start, "open", None)]
    assert [(s["frame"] - start, s["verdict"]) for s in report["switch_list"]] == [
        (6, "true"),
        (38, "false"),
    ]
    assert report["switches"] == {"to_plan": 2, "to_e2e": 0, "true": 1, "false": 1, "unjudged": 0}
    assert report["delay_ms"]["max"] == 400
    assert report["e2e"]["bad"] == 4
    assert report["episodes"] == {"count": 3, "switched": 1, "missed": 1, "open_at_end": 1}
    # The threshold can be overridden: nothing is bad above 5 m.
    assert evaluate_log(log, _tracks(world), bad_ade_m=5.0)["episodes"]["count"] == 0


def test_an_agent_started_on_the_planner_did_not_switch(world: World, tmp_path: Path) -> None:
    """The policy's start record (service.policy: the stream's record): the
    agent's bad e2e rows while it waits for its first plan open no episode, and
    that plan row is no switch; without the record the same rows are a bad
    episode and a switch to the planner."""
    agent = world.jumped
    track = world.tracks[agent]
    start = int(track.frame_ids[0])
    end = start + 40

    def write(log: Path, started: bool) -> dict:
        decisions = DecisionLog(log, {"policy": "hybrid", "models": {"switch_threshold_m": 1.0}})
        for f in range(start, end + 1):
            future = _future(track, f)
            assert future is not None
            source = "e2e" if f < start + 3 else "plan"  # waits 3 frames for its plan
            mean = future + (3.0 if source == "e2e" else 0.1)
            record = _one_agent(agent, f, source, mean, future + 3.0)
            decisions.frame(record | {"started_on_plan": [agent] if started and f == start else []})
        decisions.close()
        return evaluate_log(log, _tracks(world))

    plain = write(tmp_path / "plain.log", started=False)
    assert [(s["frame"] - start, s["verdict"]) for s in plain["switch_list"]] == [(3, "true")]
    assert plain["episodes"]["count"] == 1
    started = write(tmp_path / "started.log", started=True)
    assert started["switch_list"] == [] and started["episodes"]["count"] == 0
    assert started["switches"]["to_plan"] == 0
    assert started["ade_m"] == plain["ade_m"]


def test_a_second_loop_pass_maps_back_to_the_recording(world: World, tmp_path: Path) -> None:
    """Pass 1 of `replay --loop`: frame ids + span, agent ids + the id stride."""
    scene = world.scene
    records = list(read_decision_log(world.runs["e2e"].log))
    index_of = {scene.frame_id(0, i): i for i in range(len(scene))}
    looped = tmp_path / "looped.log"
    decisions = DecisionLog(looped, {k: v for k, v in records[0].items() if k not in ("kind", "v")})
    for rec in records[1:-1]:
        obs0, obs1 = scene.obs(0, index_of[rec["frame"]]), scene.obs(1, index_of[rec["frame"]])
        to1 = dict(zip(obs0.ids, obs1.ids))
        decisions.frame(
            rec
            | {
                "frame": obs1.frame,
                "ids": [to1[a] for a in rec["ids"]],
                "e2e_ids": [to1[a] for a in rec["e2e_ids"]],
            }
        )
    decisions.close()
    first, second = evaluate([world.runs["e2e"].log, looped], _tracks(world))["logs"]
    assert second["agent_frames"] == first["agent_frames"]
    assert second["ade_m"] == pytest.approx(first["ade_m"], rel=1e-12)


def test_a_recording_replayed_twice_into_one_run_is_evaluated_once(
    world: World, tmp_path: Path
) -> None:
    """The same recording replayed again into the same serve run (a new
    stream of the scene: its frames start over): by default the log's later
    stream is not evaluated, said with its counts, and every figure is the
    first's; `stream=2` scores the second alone, as a log of it alone."""
    records = list(read_decision_log(world.runs["hybrid"].log))
    frames = [rec for rec in records if rec.get("kind") == "frame"]
    header = {k: v for k, v in records[0].items() if k not in ("kind", "v")}

    def log_of(name: str, recs: list) -> Path:
        decisions = DecisionLog(tmp_path / name, header)
        for rec in recs:
            decisions.frame(rec)
        decisions.close()
        return tmp_path / name

    twice = log_of("twice.log", frames + frames[:50])
    once, again = evaluate([world.runs["hybrid"].log, twice], _tracks(world))["logs"]
    for name in ("agent_frames", "ade_m", "fde_m", "e2e", "episodes", "switches", "by_source"):
        assert again[name] == once[name], name
    (warning,) = [w for w in again["warnings"] if "streamed more than once" in w]
    agent_frames = sum(len(rec["ids"]) for rec in frames[:50])
    assert f"50 frame records ({agent_frames} agent-frames)" in warning
    second = evaluate([twice], _tracks(world), stream=2)["logs"][0]
    alone = evaluate([log_of("alone.log", frames[:50])], _tracks(world))["logs"][0]
    assert second["agent_frames"] == alone["agent_frames"]
    assert 0 < second["agent_frames"]["evaluated"] < once["agent_frames"]["evaluated"]
    assert second["ade_m"] == pytest.approx(alone["ade_m"], rel=1e-12)
    with pytest.raises(EvaluationError, match="no scene was streamed 3 times"):
        evaluate([twice], _tracks(world), stream=3)


def _walkers(first_frame: int, frames: int, shift_ms: int = 0) -> Recording:
    """Pedestrians P1-P3 walking across the scene's first frames, written as
    INTERACTION's pedestrian file of the same recording (the same clock unless
    shift_ms)."""
    tracks = []
    for k in range(1, 4):
        ids = np.arange(first_frame + 5 * k, first_frame + 5 * k + frames, dtype=np.int64)
        xy = np.stack([np.full(len(ids), 20.0 * k), 1.3 * 0.1 * (ids - ids[0])], axis=1)
        tracks.append(
            Track(
                AgentKey(None, k, "P"),
                AgentType.PEDESTRIAN_BICYCLE,
                ids,
                100 * ids + shift_ms,
                xy,
                np.tile([0.0, 1.3], (len(ids), 1)),
            )
        )
    return Recording("walkers", TrackFormat.PEDESTRIAN, tuple(tracks))


def test_one_recording_s_vehicle_and_pedestrian_files_are_one_scene(
    world: World, tmp_path: Path, service_models_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """replay FILE... --scene NAME: a recording's vehicle and pedestrian files
    are one scene, cars and pedestrians in the same frames; evaluate --scene
    reads the log against both files; files that are not one recording's
    are refused, naming them."""
    first = int(world.scene.first_frame)
    walkers = tmp_path / "pedestrian_tracks_000.csv"
    write_recording(_walkers(first, 60), walkers)
    files = [world.track_file, walkers]
    scene = scene_from_source(load_sources(files), "rec")
    kinds = {t.is_vehicle for i in range(20, 40) for t in scene.obs(0, i).agent_types}
    assert kinds == {True, False} and len(set(scene.ids.tolist())) == len(scene.ids)
    log = tmp_path / "rec.log"
    _run(load_models(service_models_dir), scene, "e2e", log, 80)
    argv = ["evaluate", "--decisions", str(log), "--tracks", *map(str, files)]
    assert main([*argv, "--scene", "rec", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    (own,) = report["logs"]
    expected = sum(int(scene.truth(0, i).future_valid.all(axis=1).sum()) for i in range(80))
    assert own["agent_frames"]["evaluated"] == expected
    assert own["by_source"]["cv"]["evaluated"] > 0  # the pedestrians: no route, the filter
    assert main(argv) == 2  # as two scenes: the log's one has no track file
    assert "none of its scenes" in capsys.readouterr().err
    shifted = tmp_path / "pedestrian_tracks_001.csv"
    write_recording(_walkers(first, 60, shift_ms=40), shifted)
    with pytest.raises(ValueError, match="different clocks"):
        load_sources([world.track_file, shifted])
    with pytest.raises(ValueError, match="distinct tracks"):
        load_sources([world.track_file, walkers, walkers])


# ----------------------------------------------------------------------------- the command


def test_cli_table_json_and_out_for_three_policies(
    world: World, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = [str(world.runs[p].log) for p in ("hybrid", "e2e", "plan")]
    args = ["evaluate", "--decisions", *logs, "--tracks", str(world.track_file)]
    assert main([*args, "--json", "--out", str(tmp_path / "eval")]) == 0
    out = capsys.readouterr()
    report = json.loads(out.out)
    assert json.loads((tmp_path / "eval" / "evaluation.json").read_text()) == report
    assert [log["policy"] for log in report["logs"]] == ["hybrid", "e2e", "plan"]
    plan = report["logs"][2]
    assert plan["by_source"]["plan"]["share"] > 0.3 and plan["switches"]["to_plan"] > 0
    assert plan["frame_records"] == PLAN_FRAMES
    for log in report["logs"]:
        assert sum(log["by_source"][s]["share"] for s in ("e2e", "plan", "cv")) == pytest.approx(1)
        assert math.isfinite(log["ade_m"])
    assert main(args) == 0
    table = capsys.readouterr().out
    rows = table.splitlines()
    assert rows[0].split()[:4] == ["log", "policy", "scored", "own"]
    assert [r.split()[1] for r in rows[2:5]] == ["hybrid", "e2e", "plan"]
    # The plan run covers fewer frames: every row is over its agent-frames.
    assert {int(r.split()[2]) for r in rows[2:5]} == {report["common"]["agent_frames"]}
    assert int(rows[4].split()[2]) == int(rows[4].split()[3])  # the plan run's own
    assert "ADE difference to hybrid.log" in table and "/ min(e2e.log, plan.log)" in table


def test_an_incomplete_log_is_evaluated_with_a_warning(
    world: World, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = world.runs["e2e"].log.read_bytes()
    part = tmp_path / "cut.log.part"
    part.write_bytes(data[: len(data) * 2 // 3])  # mid-record, as after a crash
    report = evaluate_log(part, _tracks(world))
    assert not report["complete"] and "incomplete" in report["warnings"][0]
    assert 0 < report["frame_records"] < WINDOW_FRAMES
    # The closed name of a log that only exists as .part: said so.
    code = main(
        ["evaluate", "--decisions", str(tmp_path / "cut.log"), "--tracks", str(world.track_file)]
    )
    assert code == 2
    assert "cut.log.part" in capsys.readouterr().err


def test_bad_inputs_are_errors_naming_the_file(
    world: World, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tracks = str(world.track_file)
    hybrid = str(world.runs["hybrid"].log)

    def error(*argv: str) -> str:
        assert main(["evaluate", *argv]) == 2
        return capsys.readouterr().err

    # Not a decision log (a track file; an empty file), a missing one.
    assert f"{tracks}: not a decision log" in error("--decisions", tracks, "--tracks", tracks)
    empty = tmp_path / "empty.log"
    empty.write_bytes(b"")
    assert str(empty) in error("--decisions", str(empty), "--tracks", tracks)
    assert "no such decision log" in error(
        "--decisions", str(tmp_path / "nope.log"), "--tracks", tracks
    )
    assert "no such file" in error("--decisions", hybrid, "--tracks", str(tmp_path / "nope.csv"))
    # A log without its end record under its final name.
    data = world.runs["hybrid"].log.read_bytes()
    cut = tmp_path / "cut.log"
    cut.write_bytes(data[: len(data) // 2])
    assert f"{cut}: decision log has no end record" in error(
        "--decisions", str(cut), "--tracks", tracks
    )

    # A track file that is not the one replayed: ids and frames that do not exist ...
    other = tmp_path / "other" / "vehicle_tracks_000.csv"
    other.parent.mkdir()
    recording = load_source(world.track_file).recording
    shifted = [
        replace(t, key=replace(t.key, track_id=t.key.track_id + 1000)) for t in recording.tracks
    ]
    write_recording(Recording(str(other), recording.format, tuple(shifted)), other)
    text = error("--decisions", hybrid, "--tracks", str(other))
    assert f"{hybrid}: no agent-frame of the log is in {other}" in text
    # ... or the same ids and frames elsewhere (positions 100 m off).
    moved = [replace(t, xy_m=t.xy_m + 100.0) for t in recording.tracks]
    write_recording(Recording(str(other), recording.format, tuple(moved)), other)
    assert f"{other} is not the file that was replayed" in error(
        "--decisions", hybrid, "--tracks", str(other)
    )

    # A header without a threshold needs --bad-ade-m.
    bare = tmp_path / "bare.log"
    records = list(read_decision_log(world.runs["e2e"].log))
    decisions = DecisionLog(bare, {"policy": "e2e"})
    for rec in records[1:-1]:
        decisions.frame({k: v for k, v in rec.items() if k != "kind"})
    decisions.close()
    assert "give --bad-ade-m" in error("--decisions", str(bare), "--tracks", tracks)
    assert main(["evaluate", "--decisions", str(bare), "--tracks", tracks, "--bad-ade-m", "2"]) == 0
    capsys.readouterr()
    assert "--bad-ade-m must be > 0" in error(
        "--decisions", hybrid, "--tracks", tracks, "--bad-ade-m", "0"
    )
    two = [load_track_scene(world.track_file, "x"), load_track_scene(other, "y")]
    with pytest.raises(EvaluationError, match="none of its scenes .* has a track file"):
        evaluate_log(world.runs["e2e"].log, two)


# ----------------------------------------------------------------------------- like with like


def _skipping(world: World, policy: str, log: Path, dropped: Callable[[int], bool]) -> set[int]:
    """A copy of a run's log without the frame records of the frame indices
    `dropped` selects (frames the service skipped); the frames kept."""
    records = list(read_decision_log(world.runs[policy].log))
    header = {k: v for k, v in records[0].items() if k not in ("kind", "v")}
    decisions = DecisionLog(log, header)
    kept = set()
    for index, rec in enumerate(records[1:-1]):
        if not dropped(index):
            decisions.frame({k: v for k, v in rec.items() if k != "kind"})
            kept.add(rec["frame"])
    decisions.close()
    return kept


def _scored_here(world: World, policy: str, frames: set[int]) -> dict[tuple[int, int], float]:
    """(frame, agent) -> published ADE, over the agent-frames of `frames` with a
    whole recorded future, from the pipeline's outputs."""
    out = {}
    for obs, result in world.runs[policy].frames:
        if obs.frame not in frames:
            continue
        for i, agent in enumerate(obs.ids):
            future = _future(world.tracks[agent], obs.frame)
            if future is not None:
                out[(obs.frame, agent)] = _ade(result.mean_xy_m[i], future)
    return out


def _skipped_runs(world: World, root: Path) -> dict[str, tuple[Path, dict[tuple[int, int], float]]]:
    """The three policies' logs, each with its own frames skipped."""
    drops: dict[str, Callable[[int], bool]] = {
        "hybrid": lambda i: i % 3 == 1,
        "e2e": lambda i: i % 4 == 2 or 12 <= i < 17,
        "plan": lambda i: i in (3, 4, 20),
    }
    out = {}
    for policy, drop in drops.items():
        log = root / f"{policy}-skipping.log"
        out[policy] = (log, _scored_here(world, policy, _skipping(world, policy, log, drop)))
    return out


def test_rows_are_over_the_agent_frames_every_log_scored(world: World, tmp_path: Path) -> None:
    runs = _skipped_runs(world, tmp_path)
    common = set.intersection(*(set(scored) for _, scored in runs.values()))
    own = {p: len(scored) for p, (_, scored) in runs.items()}
    assert common and len(set(own.values())) == 3  # the logs scored different agent-frames
    report = evaluate([log for log, _ in runs.values()], _tracks(world), bootstrap=200)
    assert report["common"]["agent_frames"] == len(common)
    assert report["common"]["agents"] == len({agent for _, agent in common})
    assert [row["policy"] for row in report["rows"]] == list(runs)
    for row, log, (policy, (_, scored)) in zip(report["rows"], report["logs"], runs.items()):
        assert row["log"] == log["file"]
        assert row["agent_frames"] == len(common)
        assert row["own_agent_frames"] == own[policy] == log["agent_frames"]["evaluated"]
        assert row["dropped_agent_frames"] == own[policy] - len(common)
        expected = np.mean([scored[k] for k in sorted(common)])
        assert row["ade_m"] == pytest.approx(expected, rel=1e-5)
        by_source = row["by_source"]
        assert sum(by_source[s]["agent_frames"] for s in ("e2e", "plan", "cv")) == len(common)
        assert sum(by_source[s]["share"] for s in ("e2e", "plan", "cv")) == pytest.approx(1)
        # Events stay the log's own.
        assert row["switches"] == log["switches"] and row["episodes"] == log["episodes"]
    diffs = {d["policy"]: d for d in report["comparison"]["ade_diff"]}
    assert report["comparison"]["baseline"] == str(runs["hybrid"][0])
    for policy in ("e2e", "plan"):
        scored, base = runs[policy][1], runs["hybrid"][1]
        expected = np.mean([scored[k] - base[k] for k in common])
        assert diffs[policy]["mean_m"] == pytest.approx(expected, rel=1e-4, abs=1e-6)
        low, high = diffs[policy]["ci95_m"]
        assert low <= diffs[policy]["mean_m"] <= high


def test_one_log_gives_its_own_numbers(world: World) -> None:
    report = evaluate([world.runs["hybrid"].log], _tracks(world))
    (row,), (log,) = report["rows"], report["logs"]
    assert row["agent_frames"] == row["own_agent_frames"] == log["agent_frames"]["evaluated"]
    assert report["common"]["agent_frames"] == row["agent_frames"]
    assert row["dropped_agent_frames"] == 0
    assert row["ade_m"] == pytest.approx(log["ade_m"], rel=1e-12)
    assert row["fde_m"] == pytest.approx(log["fde_m"], rel=1e-12)
    assert row["e2e"]["bad"] == log["e2e"]["bad"]
    for s in ("e2e", "plan", "cv"):
        assert row["by_source"][s]["agent_frames"] == log["by_source"][s]["evaluated"]
    assert report["comparison"]["ade_diff"] == [] and report["comparison"]["ade_ratio"] == []


ROW_KEYS = {
    "log",
    "policy",
    "complete",
    "agent_frames",
    "own_agent_frames",
    "dropped_agent_frames",
    "ade_m",
    "fde_m",
    "by_source",
    "e2e",
    "bad_ade_m",
    "events_over",
    "switches",
    "episodes",
    "delay_frames",
    "delay_ms",
}


def test_json_schema_baseline_and_a_reproducible_bootstrap(
    world: World, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    runs = _skipped_runs(world, tmp_path)
    logs = [str(log) for log, _ in runs.values()]
    args = ["evaluate", "--decisions", *logs, "--tracks", str(world.track_file), "--json"]

    def report(*more: str) -> dict[str, Any]:
        assert main([*args, *more]) == 0
        return dict(json.loads(capsys.readouterr().out))

    first = report("--baseline", logs[1], "--bootstrap", "300", "--seed", "3")
    assert set(first) == {
        "version",
        "horizon_frames",
        "frame_period_ms",
        "tracks",
        "common",
        "rows",
        "comparison",
        "logs",
        "warnings",
    }
    assert first["version"] == 2
    n = first["common"]["agent_frames"]
    assert {"agent_frames", "agents", "logs", "key"} <= set(first["common"])
    assert first["common"]["logs"] == 3
    for row in first["rows"]:
        assert set(row) == ROW_KEYS
        assert row["agent_frames"] == n and isinstance(row["ade_m"], float)
        assert set(row["by_source"]) >= {"e2e", "plan", "cv"}
        assert {"count", "p50", "p90", "max", "mean"} == set(row["delay_frames"])
        assert {"to_plan", "true", "false", "unjudged"} <= set(row["switches"])
        assert {"count", "switched", "missed", "open_at_end"} == set(row["episodes"])
    comparison = first["comparison"]
    assert comparison["baseline"] == logs[1]
    assert comparison["bootstrap"] == 300 and comparison["seed"] == 3
    assert comparison["confidence"] == 0.95
    assert comparison["agents"] == first["common"]["agents"]
    assert [d["log"] for d in comparison["ade_diff"]] == [logs[0], logs[2]]
    ade = {row["policy"]: row["ade_m"] for row in first["rows"]}
    for diff in comparison["ade_diff"]:
        assert set(diff) == {"log", "policy", "baseline", "mean_m", "ci95_m"}
        assert diff["mean_m"] == pytest.approx(ade[diff["policy"]] - ade["e2e"], abs=1e-9)
        low, high = diff["ci95_m"]
        assert low < high
    (ratio,) = comparison["ade_ratio"]
    assert set(ratio) == {"log", "against", "lowest", "ratio", "ci95", "oracle_ratio"}
    assert ratio["log"] == logs[0] and ratio["against"] == [logs[1], logs[2]]
    assert ratio["ratio"] == pytest.approx(ade["hybrid"] / min(ade["e2e"], ade["plan"]))
    assert ratio["ci95"][0] < ratio["ci95"][1]
    # The oracle: the better of e2e and plan only at each common agent-frame.
    scored = [score_log(Path(log), _tracks(world))[1] for log in logs]
    common = functools.reduce(np.intersect1d, [s.key for s in scored])
    assert len(common) == n
    e2e_ade, plan_ade = (s.ade[np.searchsorted(s.key, common)] for s in scored[1:])
    oracle = np.minimum(e2e_ade, plan_ade).mean() / min(e2e_ade.mean(), plan_ade.mean())
    assert ratio["oracle_ratio"] == pytest.approx(oracle)
    assert ratio["oracle_ratio"] < 1.0  # neither policy is better at every agent-frame

    # Seeded: the same seed gives the same intervals, another seed others.
    assert report("--baseline", logs[1], "--bootstrap", "300", "--seed", "3") == first
    other = report("--baseline", logs[1], "--bootstrap", "300", "--seed", "4")
    assert other["comparison"]["ade_diff"][0]["ci95_m"] != comparison["ade_diff"][0]["ci95_m"]
    assert other["rows"] == first["rows"]
    # No resamples: the differences without intervals; the first log by default.
    bare = report("--bootstrap", "0")["comparison"]
    assert bare["baseline"] == logs[0] and bare["bootstrap"] == 0
    assert all(d["ci95_m"] is None for d in bare["ade_diff"])

    assert main([*args, "--baseline", str(tmp_path / "other.log")]) == 2
    assert "is not one of the decision logs" in capsys.readouterr().err
    assert main([*args, "--bootstrap", "-1"]) == 2
    assert "--bootstrap must be >= 0" in capsys.readouterr().err


def test_an_identical_row_differs_by_zero_with_a_zero_width_interval(
    world: World, tmp_path: Path
) -> None:
    copy = tmp_path / "copy.log"
    shutil.copyfile(world.runs["hybrid"].log, copy)
    report = evaluate([world.runs["hybrid"].log, copy], _tracks(world), bootstrap=500, seed=1)
    first, second = report["rows"]
    assert {k: v for k, v in first.items() if k != "log"} == {
        k: v for k, v in second.items() if k != "log"
    }
    (diff,) = report["comparison"]["ade_diff"]
    assert diff["mean_m"] == 0.0 and diff["ci95_m"] == [0.0, 0.0]
    assert report["comparison"]["agents"] >= 2  # an interval was drawn


def _offset_log(
    world: World, log: Path, offset_m: Callable[[int], float], dropped: Callable[[int], bool]
) -> dict[tuple[int, int], float]:
    """A hand-written log publishing each agent's recorded future shifted by
    offset_m(agent) along x (so its ADE is that offset), over the agent-frames
    with a whole future of the frames not `dropped`; (frame, agent) -> offset."""
    decisions = DecisionLog(log, {"policy": "e2e", "models": {"switch_threshold_m": 50.0}})
    written = {}
    for index in range(len(world.scene)):
        obs = world.scene.obs(0, index)
        if dropped(index):
            continue
        ids, means = [], []
        for agent in obs.ids:
            future = _future(world.tracks[agent], obs.frame)
            if future is not None:
                ids.append(agent)
                means.append(future + np.array([offset_m(agent), 0.0]))
                written[(obs.frame, agent)] = offset_m(agent)
        if ids:
            decisions.frame(
                {
                    "scene": world.scene.name,
                    "frame": obs.frame,
                    "ids": ids,
                    "source": ["e2e"] * len(ids),
                    "mean": encode_array(np.stack(means).astype(np.float32)),
                    "e2e_ids": [],
                    "e2e_mean": encode_array(np.zeros((0, FUTURE_FRAMES, 2), np.float32)),
                    "switches": [],
                }
            )
    decisions.close()
    return written


def test_the_interval_contains_a_constructed_difference(world: World, tmp_path: Path) -> None:
    """Log b's predictions are log a's plus an offset per agent (0.5 m or 1.5 m):
    the difference over the common agent-frames is known exactly."""
    a = _offset_log(world, tmp_path / "a.log", lambda agent: 0.2, lambda i: i % 5 == 0)
    b = _offset_log(
        world, tmp_path / "b.log", lambda agent: 0.7 + (agent % 2), lambda i: i % 7 == 3
    )
    common = set(a) & set(b)
    truth = np.mean([b[k] - a[k] for k in common])
    report = evaluate([tmp_path / "a.log", tmp_path / "b.log"], _tracks(world), seed=5)
    assert report["rows"][1]["agent_frames"] == len(common)
    (diff,) = report["comparison"]["ade_diff"]
    assert diff["mean_m"] == pytest.approx(truth, abs=1e-3)  # float32 means
    low, high = diff["ci95_m"]
    assert 0.5 < low < truth < high < 1.5


def _agents_data(rng: np.random.Generator, agents: int, true_diff: float) -> tuple[Any, Any]:
    """Per agent-frame ADE differences: true_diff + an agent's own effect (sd
    0.5 m) + small per-frame noise; 10 to 40 agent-frames an agent."""
    frames = rng.integers(10, 41, size=agents)
    label = np.repeat(np.arange(agents), frames)
    value = true_diff + np.repeat(rng.normal(0.0, 0.5, agents), frames)
    return label, value + rng.normal(0.0, 0.05, len(label))


def test_the_agent_bootstrap_covers_and_narrows_with_more_agents() -> None:
    rng = np.random.default_rng(11)
    true_diff = 0.3
    label, value = _agents_data(rng, 200, true_diff)
    low, high = percentile_interval(bootstrap_means(label, value, 1000, seed=0)[:, 0])
    assert low < true_diff < high
    few = label < 20  # the first 20 of the same agents
    f_low, f_high = percentile_interval(bootstrap_means(label[few], value[few], 1000, seed=0)[:, 0])
    assert f_low < true_diff < f_high
    assert f_high - f_low > 2 * (high - low)  # about sqrt(10) times wider
    # Coverage over datasets: resampling agents holds about 95 %; resampling
    # agent-frames as if independent understates the interval and misses often.
    by_agent = by_frame = 0
    trials = 100
    for _ in range(trials):
        label, value = _agents_data(rng, 30, true_diff)
        lo, hi = percentile_interval(bootstrap_means(label, value, 300, seed=1)[:, 0])
        by_agent += lo < true_diff < hi
        frame = np.arange(len(label))
        lo, hi = percentile_interval(bootstrap_means(frame, value, 300, seed=1)[:, 0])
        by_frame += lo < true_diff < hi
    assert by_agent >= 0.8 * trials  # 89 of 100 here
    assert by_frame <= 0.5 * trials  # 29 of 100 here
    # Seeded; every row on the same resamples; a zero row stays exactly zero.
    both = bootstrap_means(label, np.vstack([value, np.zeros_like(value)]), 50, seed=2)
    assert np.allclose(both[:, 0], bootstrap_means(label, value, 50, seed=2)[:, 0], rtol=1e-12)
    assert not both[:, 1].any()


def test_coverage_of_the_published_regions_per_source_and_bucket(
    world: World, tmp_path: Path
) -> None:
    """A log whose e2e predictions miss by exactly 1 std (even agents, inside
    the 1-sigma region of radius 1.52) or 2 std (odd ones: outside it, inside
    the 2-sigma one of radius 2.49) along x, and whose cv predictions miss by 3."""
    log = tmp_path / "covered.log"
    decisions = DecisionLog(log, {"policy": "e2e", "models": {"switch_threshold_m": 50.0}})
    steps = {"even": 0, "odd": 0}
    std_m = 0.5
    for index in range(len(world.scene)):
        obs = world.scene.obs(0, index)
        ids, sources, means = [], [], []
        for agent in obs.ids:
            future = _future(world.tracks[agent], obs.frame)
            if future is None:
                continue
            cv = agent % 5 == 0
            miss = 3.0 if cv else (1.0 if agent % 2 == 0 else 2.0)
            ids.append(agent)
            sources.append("cv" if cv else "e2e")
            means.append(future + np.array([miss * std_m, 0.0]))
            if not cv:
                steps["even" if agent % 2 == 0 else "odd"] += FUTURE_FRAMES
        if ids:
            mean = np.stack(means)
            decisions.frame(
                _record(world.scene.name, obs.frame, ids, sources, mean, np.full_like(mean, std_m))
            )
    decisions.close()
    assert steps["even"] and steps["odd"]
    (log_report,) = evaluate([log], _tracks(world))["logs"]
    coverage = log_report["coverage"]
    assert coverage["buckets"] == ["1-10", "11-20", "21-30"]
    e2e, cv = coverage["sources"]["e2e"], coverage["sources"]["cv"]
    assert e2e["resolved_steps"] == steps["even"] + steps["odd"]
    inside_one = steps["even"] / (steps["even"] + steps["odd"])
    np.testing.assert_allclose(e2e["coverage"][0], [inside_one] * 3)
    np.testing.assert_allclose(e2e["coverage"][1], [1.0] * 3)
    np.testing.assert_allclose(cv["coverage"], [[0.0] * 3, [0.0] * 3])
    assert "plan" not in coverage["sources"]
    # the pipeline's logs carry their stds; a log without (an older service) has
    # no coverage, and the table says so
    (served,) = evaluate([world.runs["e2e"].log], _tracks(world))["logs"]
    assert served["coverage"]["sources"]["e2e"]["resolved_steps"] > 0
    _offset_log(world, tmp_path / "plain.log", lambda a: 0.5, lambda i: False)
    report = evaluate([tmp_path / "plain.log"], _tracks(world))
    assert report["logs"][0]["coverage"] is None
    assert "the log has no published stds" in format_table(report)


def test_when_a_bad_prediction_shows_its_failure(world: World, tmp_path: Path) -> None:
    """A log whose odd agents' e2e predictions drift off by 0.11 m per step
    (bad: ADE 1.7 m; error over 0.5 m from step 5; outside the 2-sigma region
    of their 0.1 m stds, radius 2.49, from step 3) and whose even agents' miss
    by 0.05 m throughout; every third agent is published from the planner with
    its e2e prediction in the e2e rows (no e2e std published for it)."""
    log = tmp_path / "drift.log"
    decisions = DecisionLog(log, {"policy": "hybrid", "models": {"switch_threshold_m": 1.0}})
    drift = 0.11 * np.arange(1, FUTURE_FRAMES + 1)
    counts = {"bad": 0, "bad_on_e2e": 0}
    for index in range(len(world.scene)):
        obs = world.scene.obs(0, index)
        ids, sources, means, e2e_ids, e2e_means = [], [], [], [], []
        for agent in obs.ids:
            future = _future(world.tracks[agent], obs.frame)
            if future is None:
                continue
            e2e = future.copy()
            e2e[:, 0] += drift if agent % 2 else 0.05
            on_plan = agent % 3 == 0
            ids.append(agent)
            sources.append("plan" if on_plan else "e2e")
            means.append(future if on_plan else e2e)
            if on_plan:
                e2e_ids.append(agent)
                e2e_means.append(e2e)
            if agent % 2:
                counts["bad"] += 1
                counts["bad_on_e2e"] += not on_plan
        if ids:
            mean = np.stack(means)
            rows = np.stack(e2e_means) if e2e_means else None
            decisions.frame(
                _record(
                    world.scene.name,
                    obs.frame,
                    ids,
                    sources,
                    mean,
                    np.full_like(mean, 0.1),
                    e2e_ids,
                    rows,
                )
            )
    decisions.close()
    assert counts["bad"] > counts["bad_on_e2e"] > 0
    visible = evaluate_log(log, _tracks(world))["bad_e2e_visible"]
    assert visible["error_over_m"] == 0.5
    to_error, outside = visible["steps_to_error"], visible["steps_outside_2_sigma"]
    assert (to_error["count"], to_error["p50"], to_error["max"]) == (counts["bad"], 5, 5)
    assert (outside["count"], outside["p50"], outside["max"]) == (counts["bad_on_e2e"], 3, 3)
    # with every prediction bad, the even agents' (0.05 m off: never over 0.5 m,
    # never outside 2 sigma) count as not within the horizon
    everything = evaluate_log(log, _tracks(world), bad_ade_m=0.01)["bad_e2e_visible"]
    assert everything["steps_to_error"]["max"] == FUTURE_FRAMES + 1
    assert everything["steps_outside_2_sigma"]["max"] == FUTURE_FRAMES + 1
    assert everything["steps_to_error"]["count"] > to_error["count"]


def test_what_waiting_for_a_plan_costs(world: World, tmp_path: Path) -> None:
    """A hand-written log around one recorded agent: a switch recorded at +5
    while the agent stays on e2e for two frames (3 m off along each axis), then
    its plans (0.1 m off) from +7 on; a second switch at +40 published from the
    planner at once waits for nothing."""
    agent = world.jumped
    track = world.tracks[agent]
    start = int(track.frame_ids[0])
    end = int(track.frame_ids[-1]) - FUTURE_FRAMES
    assert end - start >= 60
    log = tmp_path / "pending.log"
    decisions = DecisionLog(log, {"policy": "hybrid", "models": {"switch_threshold_m": 1.0}})
    for f in range(start, end + 1):
        future = _future(track, f)
        assert future is not None
        k = f - start
        source = "plan" if 7 <= k < 20 or k >= 40 else "e2e"
        off = 3.0 if k in (5, 6) else 0.1
        decisions.frame(
            {
                "scene": "anything",
                "frame": f,
                "ids": [agent],
                "source": [source],
                "mean": encode_array((future + off)[None]),
                "e2e_ids": [agent] if source != "e2e" else [],
                "e2e_mean": encode_array(
                    (future + 0.1)[None] if source != "e2e" else np.zeros((0, 30, 2))
                ),
                "switches": [[agent, "plan", 9.0, 3]] if k in (5, 40) else [],
            }
        )
    decisions.close()
    report = evaluate_log(log, _tracks(world))
    pending = report["pending_plan"]
    evaluated = report["agent_frames"]["evaluated"]
    assert pending["agent_frames"] == 2 and pending["share"] == 2 / evaluated
    np.testing.assert_allclose(pending["ade_m"], 3.0 * np.sqrt(2), rtol=1e-5)
    np.testing.assert_allclose(pending["first_plan_ade_m"], 0.1 * np.sqrt(2), rtol=1e-4)
    assert [s["frame"] - start for s in report["switch_list"]] == [5, 40]


def test_the_modes_nearest_ade_over_the_agent_frames_that_have_them(
    world: World, tmp_path: Path
) -> None:
    """A log whose predictions all miss by 2 m sideways; agents with an even id
    have two modes, one 0.5 m off and one 4 m off: over their agent-frames
    the published ADE is 2 m and the nearest 0.5 m. Logs before modes have none."""
    log = tmp_path / "modes.log"
    decisions = DecisionLog(log, {"policy": "e2e", "models": {"switch_threshold_m": 50.0}})
    with_modes = 0
    for index in range(len(world.scene)):
        obs = world.scene.obs(0, index)
        ids, means, owners, modes = [], [], [], []
        for agent in obs.ids:
            future = _future(world.tracks[agent], obs.frame)
            if future is None:
                continue
            ids.append(agent)
            means.append(future + np.array([0.0, 2.0]))
            if agent % 2 == 0:
                owners += [agent, agent]
                modes += [future + np.array([4.0, 0.0]), future - np.array([0.0, 0.5])]
                with_modes += 1
        if not ids:
            continue
        record = _record(world.scene.name, obs.frame, ids, ["e2e"] * len(ids), np.stack(means))
        mode_mean = np.stack(modes) if modes else np.zeros((0, FUTURE_FRAMES, 2))
        record["mode_ids"] = owners
        record["mode_p"] = encode_array(np.full(len(owners), 0.25, np.float32))
        record["mode_mean"] = encode_array(mode_mean.astype(np.float32))
        decisions.frame(record)
    decisions.close()
    assert with_modes
    report = evaluate_log(log, _tracks(world))
    assert report["modes"]["agent_frames"] == with_modes
    assert report["modes"]["ade_m"] == pytest.approx(2.0, rel=1e-5)
    assert report["modes"]["nearest_ade_m"] == pytest.approx(0.5, rel=1e-5)
    assert report["ade_m"] == pytest.approx(2.0, rel=1e-5)
    _offset_log(world, tmp_path / "plain.log", lambda a: 0.5, lambda i: False)
    plain = evaluate_log(tmp_path / "plain.log", _tracks(world))
    assert plain["modes"] == {"agent_frames": 0, "ade_m": None, "nearest_ade_m": None}
    table = format_table(evaluate([log, tmp_path / "plain.log"], _tracks(world)))
    assert table.count("modes (other ways") == 1 and "0.50 m the nearest" in table


def test_logs_are_labelled_by_the_shortest_part_of_their_paths_that_tells_them_apart(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.offline.comparison import short_labels

    labels = short_labels(["runs/a/hybrid/d.msgpack", "runs/b/hybrid/d.msgpack", "e2e/d.msgpack",
                           "plan.msgpack"])  # fmt: skip
    assert labels == {"runs/a/hybrid/d.msgpack": "a/hybrid/d.msgpack",
                      "runs/b/hybrid/d.msgpack": "b/hybrid/d.msgpack",
                      "e2e/d.msgpack": "e2e/d.msgpack", "plan.msgpack": "plan.msgpack"}  # fmt: skip
    tracks = tmp_path / "tracks.csv"
    tracks.write_text("")
    log = tmp_path / "d.msgpack"
    assert main(["evaluate", "--decisions", str(log), str(log), "--tracks", str(tracks)]) == 2
    assert "the same log given twice" in capsys.readouterr().err
