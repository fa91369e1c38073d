"""The latency benchmark (service.bench.latency): a short real run on loopback with the
service and the echo in their own processes. Structure and sanity only: the
timing targets are a benchmark's, never asserted here."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.bench.latency import run_latency
from service.bench.latency_config import LatencyConfig
from service.bench.latency_report import format_table

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_a_short_run_accounts_for_every_frame_and_writes_its_files(
    service_models_dir: Path, tmp_path: Path
) -> None:
    config = LatencyConfig(
        agents=6,
        speed=1.0,
        seconds=2.0,
        planner_agents=2,
        lead_in_s=1.5,
        out=tmp_path / "out",
        models_dir=service_models_dir,
    )
    result = run_latency(config, log=None)

    assert result["scene"]["agents_per_frame"] == {"min": 6, "max": 6}
    counts = result["counts"]
    sent = counts["frames_sent"]
    assert sent == config.lead_in_frames + config.measured_frames
    assert counts["frames_in"] == sent, "an observation was lost"
    accounted = (
        counts["frames_predicted"]
        + counts["frames_skipped"]
        + sum(counts["rejected"].values())
        + counts["internal_errors"]
    )
    assert accounted == counts["frames_in"]
    assert counts["preds_received"] == counts["frames_predicted"]
    # the skip target counts the measured window's frames with no prediction
    assert counts["measured_frames_not_predicted"] == (
        counts["frames_sent_measured"] - counts["preds_received_measured"]
    )
    assert counts["echo_sent"] == config.measured_frames
    assert counts["echo_received"] == counts["echo_sent"]

    for key in ("e2e_ms", "echo_ms"):
        stats = result[key]
        assert stats["n"] > 0
        assert 0 < stats["p50"] <= stats["p90"] <= stats["p99"] <= stats["max"]
    assert result["e2e_ms"]["n"] == counts["preds_received_measured"]
    assert result["ratio"]["p50"] == pytest.approx(
        result["e2e_ms"]["p50"] / result["echo_ms"]["p50"]
    )
    stages = result["stages_ms"]
    for name in ("obs_transit", "queue", "intake", "routes", "tracks", "detector", "lstm", "plans"):
        assert stages[name]["n"] > 0 and stages[name]["p50"] >= 0
    # the worker's time after each publication, from the service's status
    after = result["after_publish_ms"]
    assert after["total"]["n"] >= result["counts"]["frames_predicted"] > 0
    for step in ("plan_job", "learn", "record"):
        assert after[step]["n"] == after["total"]["n"]
        assert after[step]["p50"] <= after["total"]["max"]
    assert stages["service"]["p50"] <= result["e2e_ms"]["max"]
    # the planner's agents were published with its plans (in some frame: on a
    # loaded machine its plans can lag for part of a 2 s window, which the
    # benchmark's p50 reports and this test does not judge)
    assert result["agents_by_source"]["plan"]["max"] >= config.planner_agents
    assert result["age_of_newest_prediction"]["frames"]["n"] == result["e2e_ms"]["n"]
    assert set(result["targets"]) >= {
        "p50_ratio",
        "p99_ratio",
        "p99_ms",
        "no_observation_lost",
        "queue_p99_ms",
        "no_frame_skipped",
        "tracks_p50_ms",
    }
    # the plans came from the planner process, and every one of them was counted
    planner = result["planner"]
    assert planner["restarts"] == 0 and planner["plans_solved"] >= config.planner_agents
    assert planner["solve_ms"]["n"] >= 1

    json_path, png_path = (Path(p) for p in result["files"])
    assert json_path.parent == png_path.parent == tmp_path / "out"
    assert png_path.read_bytes()[:8] == PNG_SIGNATURE
    doc = json.loads(json_path.read_text())
    assert doc["counts"] == counts
    assert len(doc["samples"]["e2e_ms"]) == result["e2e_ms"]["n"]
    assert not [p for p in json_path.parent.iterdir() if p.name.startswith(".")]

    table = format_table(result)
    assert "end to end" in table and "bare zenoh echo" in table and "skipped" in table


def test_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError, match="planner_agents"):
        LatencyConfig(agents=3, planner_agents=4)
    with pytest.raises(ValueError, match="speed"):
        LatencyConfig(speed=-1.0)


def test_as_fast_as_possible_loses_no_observation(service_models_dir: Path) -> None:
    config = LatencyConfig(
        agents=4,
        speed=0.0,
        seconds=1.5,
        planner_agents=1,
        lead_in_s=1.2,
        out=None,
        models_dir=service_models_dir,
    )
    result = run_latency(config, log=None)
    counts = result["counts"]
    assert counts["frames_in"] == counts["frames_sent"]
    assert (
        counts["frames_predicted"]
        + counts["frames_skipped"]
        + sum(counts["rejected"].values())
        + counts["internal_errors"]
        == counts["frames_in"]
    )
    assert counts["sent_frames_not_predicted"] == counts["frames_skipped"] + counts[
        "internal_errors"
    ] + sum(counts["rejected"].values())
    assert counts["measured_frames_not_predicted"] <= counts["sent_frames_not_predicted"]
    skipped_target = result["targets"]["no_frame_skipped"]
    assert skipped_target["value"] == counts["measured_frames_not_predicted"]
    age = result["age_of_newest_prediction"]["frames"]
    assert age["n"] > 0 and 0 <= age["p50"] <= age["max"] < counts["frames_sent"]
    assert counts["echo_received"] == counts["echo_sent"] > 0
    assert "files" not in result


def test_the_pipeline_benchmark_times_every_stage_in_both_passes(service_models_dir: Path) -> None:
    from service.bench.pipeline import bench_pipeline

    result = bench_pipeline(
        service_models_dir, agents=4, frames=6, pause_s=0.01, planner_agents=1, lead_in=12
    )
    for key in ("back_to_back_ms", "paused_ms"):
        stages = result[key]
        pipeline_stages = {"routes", "tracks", "detector", "ways", "lstm", "cv", "policy", "plans"}
        assert set(stages) == pipeline_stages | {"frame"}
        assert all(s["n"] == 6 for s in stages.values())
        # the frame's time holds every stage's
        parts = sum(stages[name]["mean"] for name in stages if name != "frame")
        assert parts <= stages["frame"]["mean"]
    ratio = result["paused_over_back_to_back"]["p50"]
    assert ratio == pytest.approx(
        result["paused_ms"]["frame"]["p50"] / result["back_to_back_ms"]["frame"]["p50"]
    )
    with pytest.raises(ValueError, match="frames"):
        bench_pipeline(service_models_dir, frames=0)
