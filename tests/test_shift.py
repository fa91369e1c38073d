"""`hybrid-predict shift` and the demo: real serve processes on loopback, a tiny
generated roundabout and the tiny session models. One live run of the demo
(the in-distribution and the noise stream side by side, three policies and the
Kalman-only baseline) feeds the live tests; the option checks start no service."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from service.cli import main
from service.offline.demo import STREAMS as DEMO_STREAMS
from service.offline.demo import DemoConfig, format_demo, run_demo
from service.offline.first_use import ensure_models
from service.offline.live import LiveRun, LiveStream, run_live
from service.offline.shift import (
    POLICIES,
    ShiftConfig,
    format_table,
    groups,
    plan_streams,
    run_shift,
    scenes_dir,
)
from service.offline.training import TrainingData, made_from
from service.policy import Policy

FRAMES = 160  # the scenario cut to its first 16 s: short replays, a light load


def short_scenario(config: ShiftConfig) -> None:
    """The demo's roundabout scenario of each seed where the demo looks for it,
    cut to FRAMES."""
    from replay.interaction import read_recording, write_recording
    from replay.synth.dataset import RunFiles, generate
    from replay.synth.scenario import ScenarioConfig

    for seed in config.seeds:
        files = generate(ScenarioConfig("roundabout", config.minutes, seed), scenes_dir(config))
        recording = read_recording(files.files.tracks)
        end = min(int(t.frame_ids[0]) for t in recording.tracks) + FRAMES
        tracks = []
        for track in recording.tracks:
            keep = track.frame_ids < end
            if keep.any():
                heading = None if track.heading_rad is None else track.heading_rad[keep]
                tracks.append(
                    replace(
                        track,
                        frame_ids=track.frame_ids[keep],
                        timestamp_ms=track.timestamp_ms[keep],
                        xy_m=track.xy_m[keep],
                        velocity_mps=track.velocity_mps[keep],
                        heading_rad=heading,
                    )
                )
        write_recording(replace(recording, tracks=tuple(tracks)), files.files.tracks)
        assert RunFiles.of(scenes_dir(config), "roundabout", seed).complete()


def short_shift(out_dir: Path, models_dir: Path, work_dir: Path, **options: Any) -> ShiftConfig:
    """The demo's streams of 0.05 minutes, their scenarios cut to FRAMES."""
    config = ShiftConfig(
        out_dir=out_dir,
        models_dir=models_dir,
        work_dir=work_dir,
        streams=DEMO_STREAMS,
        minutes=0.05,
        **options,
    )
    short_scenario(config)
    return config


@pytest.fixture(scope="module")
def demo(service_models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The demo's two streams, side by side (four serve runs: the demo's three
    policies and the Kalman-only baseline, not eight)."""
    out = tmp_path_factory.mktemp("demo")
    config = short_shift(
        out, service_models_dir, out / "work", side_by_side=True, rerun=True, cv_baseline=True
    )
    return run_shift(config, log=None) | {"out": out}


def test_the_demo_is_shift_on_its_two_streams(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.offline.demo as demo_module

    seen: list[ShiftConfig] = []
    monkeypatch.setattr(demo_module, "run_shift", lambda config, log: seen.append(config) or {})
    run_demo(DemoConfig(out_dir=tmp_path, minutes=0.5, speed=3.0), log=None)
    (config,) = seen
    assert config.streams == ("in_distribution", "noise") and not config.side_by_side
    assert (config.out_dir, config.minutes, config.speed) == (tmp_path, 0.5, 3.0)


def test_each_stream_is_scored_over_the_same_agent_frames_of_every_log(
    demo: dict[str, Any],
) -> None:
    assert [row["stream"] for row in demo["rows"]] == ["in_distribution", "noise"]
    for row in demo["rows"]:
        report = row["report"]
        assert [r["policy"] for r in report["rows"]] == ["hybrid", "e2e", "plan", "cv"]
        assert len({r["log"] for r in report["rows"]}) == 4
        assert report["common"]["logs"] == 4
        assert row["agent_frames"] == report["common"]["agent_frames"] > 0
        assert all(r["agent_frames"] == row["agent_frames"] for r in report["rows"])
        assert all(r["own_agent_frames"] >= row["agent_frames"] for r in report["rows"])
        assert {k for k, v in row["ade_m"].items() if v is not None} == {
            "hybrid",
            "e2e",
            "plan",
            "cv",
        }
        assert row["hybrid_over_cv"] == pytest.approx(row["ade_m"]["hybrid"] / row["ade_m"]["cv"])
        # the ratio target stays min(e2e, plan): the baseline is reported, not a target
        (ratio,) = report["comparison"]["ade_ratio"]
        assert [Path(p).parent.name for p in ratio["against"]] == ["e2e", "plan"]
        for target in row["targets"].values():
            assert target["met"] in (True, False, None)
    shift = json.loads((demo["out"] / "shift.json").read_text())
    assert [row["stream"] for row in shift["rows"]] == ["in_distribution", "noise"]


def test_noise_changes_what_the_service_observed(demo: dict[str, Any]) -> None:
    (runs,) = demo["runs"].values()
    for policy in ("hybrid", "e2e", "plan", "cv"):
        clean, noisy = (s["observed"] for s in runs[policy]["streams"])
        assert clean["frames"] == noisy["frames"] > 0
        assert clean["position_m"]["max"] < 1e-3  # float32 rounding at most
        # N(0.5, 0.1) m per coordinate: about 0.5 * sqrt(2) m off the recording
        assert 0.6 < noisy["position_m"]["mean"] < 0.8
        assert noisy["velocity_mps"]["p50"] > 0.5
    step1 = [row["report"]["logs"][0]["step1_error_m_median"] for row in demo["rows"]]
    assert step1[1] > step1[0]  # the noisy stream's predictions start off the recording


def test_the_kalman_baseline_publishes_every_agent_from_the_filter(demo: dict[str, Any]) -> None:
    from service.decision_log import read_decision_log

    path = demo["out"] / "in_distribution+noise" / "cv" / "decisions.msgpack"
    frames = [r for r in read_decision_log(path) if r["kind"] == "frame"]
    sources = {s for r in frames for s in r["source"]}
    assert frames and sources == {"cv"}
    assert sum(len(r["e2e_ids"]) for r in frames) > 0  # the LSTM still ran (logged beside)


def test_table_and_demo_name_each_stream(demo: dict[str, Any]) -> None:
    table = format_table(demo)
    assert "| in_distribution |" in table and "| noise |" in table
    assert "hybrid / e2e <= 1.03" in table and "hybrid / min(e2e, plan) <= 0.9" in table
    assert "| cv ADE m | hybrid / cv |" in table
    assert {len(line.split("|")) for line in table.splitlines() if line.startswith("|")} == {15}
    text = format_demo(demo)
    assert "end-to-end latency" in text and "noise 0.5,0.1 m" in text
    rerun = Path(sys.executable).with_name("rerun")
    for run in demo["runs"]["in_distribution+noise"].values():  # one recording per policy
        command = [str(rerun), "rrd", "verify", run["recording"]]
        verify = subprocess.run(command, capture_output=True)
        assert verify.returncode == 0, verify.stderr


def test_streams_share_a_serve_run_only_side_by_side(tmp_path: Path) -> None:
    config = ShiftConfig(out_dir=tmp_path, work_dir=tmp_path)
    streams = plan_streams(config)
    assert [s.name for s in streams] == list(config.streams)
    assert [len(g) for g in groups(streams, side_by_side=False)] == [1] * len(streams)
    together = groups(streams, side_by_side=True)
    assert [[s.name for s in g] for g in together] == [
        ["in_distribution", "noise"],
        ["new_map_merge", "new_map_intersection"],
        ["held_out_exits"],
    ]
    assert {s.data for s in together[1]} == {TrainingData(("roundabout",))}
    assert together[2][0].data == TrainingData(("roundabout",), "east")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--noise", "0.5"], "--noise '0.5': want MEAN,STD"),
        (["--speed", "0"], "--speed must be > 0"),
        (["--minutes", "-1"], "minutes must be > 0"),
        (["--streams", "recording"], "the 'recording' stream and a recording file go together"),
        (["--recording", "missing.csv"], "missing.csv: no such file"),
        (["--route-prior", "missing.json"], "missing.json: no such file"),
    ],
)
def test_bad_options_are_refused_by_name(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["shift", "--out", str(tmp_path / "out"), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "shift.json").exists()


def test_route_priors_go_to_every_serve_run_and_are_checked_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.offline.live import _serve_command

    prior = tmp_path / "prior.json"
    prior.write_text("{}")
    assert main(["shift", "--out", str(tmp_path / "out"), "--route-prior", str(prior)]) == 2
    assert "--route-prior: " in (err := capsys.readouterr().err) and "not a route prior" in err
    assert not (tmp_path / "out").exists()
    stream = LiveStream(tmp_path / "tracks.csv", "a")
    command = _serve_command(
        LiveRun(tmp_path, (stream,), tmp_path, route_priors=(prior, tmp_path / "b.json")),
        7447, tmp_path / "d.msgpack", None,
    )  # fmt: skip
    i = command.index("--route-prior")
    other = str(tmp_path / "b.json")
    assert command[i : i + 4] == ["--route-prior", str(prior), "--route-prior", other]


def test_a_training_seed_is_refused(
    service_models_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["shift", "--models", str(service_models_dir), "--out", str(tmp_path)]
    assert main([*argv, "--seed", "1", "--streams", "in_distribution"]) == 2
    assert "seed 1: the roundabout run of that seed is in the training data" in (
        capsys.readouterr().err
    )


def test_models_of_other_training_data_are_refused(
    service_models_dir: Path, tmp_path: Path
) -> None:
    from service.models import load_models

    assert made_from(load_models(service_models_dir).manifest) == TrainingData()
    with pytest.raises(ValueError, match="trained on every map, not on roundabout"):
        ensure_models(service_models_dir, tmp_path, data=TrainingData(("roundabout",)))
    with pytest.raises(ValueError, match="needs exactly one map"):
        TrainingData(("merge", "roundabout"), "east")


def test_live_run_refuses_bad_runs_before_starting_serve(tmp_path: Path) -> None:
    stream = LiveStream(tmp_path / "tracks.csv", "a")
    with pytest.raises(ValueError, match="speed must be > 0"):
        LiveRun(tmp_path, (stream,), tmp_path, Policy.HYBRID, speed=0.0)
    with pytest.raises(ValueError, match="distinct scene names"):
        LiveRun(tmp_path, (stream, stream), tmp_path)
    with pytest.raises(ValueError, match="STD >= 0"):
        LiveStream(tmp_path / "tracks.csv", "a", noise=(0.5, -1.0))
    with pytest.raises(ValueError, match="not a models folder"):
        run_live(LiveRun(tmp_path, (stream,), tmp_path / "out"), log=None)


def test_in_process_runs_give_the_same_logs_and_table_twice(
    service_models_dir: Path, tmp_path: Path
) -> None:
    """shift --in-process: the pipeline in this process, no serve and no clock,
    writing the decision logs `evaluate` scores; two runs decide alike to the
    last digit, a second seed is a scene of its own (the first seed's agent-frames
    score as they did alone), and the noise stream's frames are the noisy ones."""
    from service.offline.comparison import evaluate
    from service.offline.evaluate import load_track_scene

    results = []
    for run, seeds in (("a", (7,)), ("b", (7, 8))):
        config = short_shift(
            tmp_path / run, service_models_dir, tmp_path / "work", seeds=seeds, in_process=True
        )
        results.append(run_shift(config, log=None))
    alone, both = results
    for row, again in zip(alone["rows"], both["rows"], strict=True):
        assert again["scenes"] == [row["scenes"][0], row["scenes"][0].replace("-7", "-8")]
        assert again["agent_frames"] > row["agent_frames"] > 0
        assert {r["policy"] for r in row["report"]["rows"]} == {"hybrid", "e2e", "plan"}
        logs = [tmp_path / "b" / row["stream"] / p.value / "decisions.msgpack" for p in POLICIES]
        first = load_track_scene(Path(row["tracks"][0]), row["scenes"][0])
        report = evaluate(logs, [first], None, bootstrap=0)
        assert report["common"]["agent_frames"] == row["agent_frames"]
        for mine, theirs in zip(report["rows"], row["report"]["rows"], strict=True):
            assert mine["ade_m"] == theirs["ade_m"] and mine["switches"] == theirs["switches"]
    clean, noisy = (row["ade_m"]["e2e"] for row in alone["rows"])
    assert noisy > clean + 0.1  # the noise stream's positions are off by about 0.7 m
    assert both["config"]["in_process"] is True and both["config"]["seeds"] == [7, 8]
    with pytest.raises(ValueError, match="no Rerun recording"):
        replace(config, rerun=True)
    with pytest.raises(ValueError, match="several seeds need in_process"):
        replace(config, in_process=False)
