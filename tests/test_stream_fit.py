"""Detector thresholds fitted on streams (service.offline.stream_fit).

A short generated merge stream is recorded once through the real pipeline
under the e2e policy. The simulated hybrid policy must switch exactly where
the pipeline itself switches under the hybrid policy at the same threshold
(the recording stands in for the service), its false-switch counts must follow
the threshold, and the fit must meet its rate. The session's trained models
carry stream-fitted thresholds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from replay.sources import load_source
from replay.stream.scene import ReplayScene, scene_from_source
from replay.synth.dataset import generate
from replay.synth.scenario import ScenarioConfig
from replay.types import Source
from service.models import ServiceModels, load_models
from service.offline.stream_fit import RecordedFrame, fit_threshold, record_stream, simulate
from service.pipeline import Pipeline, PipelineConfig
from service.policy import Policy, SwitchingConfig


@pytest.fixture(scope="module")
def stream(
    tmp_path_factory: pytest.TempPathFactory, service_models_dir: Path
) -> tuple[ServiceModels, ReplayScene, list[RecordedFrame]]:
    summary = generate(
        ScenarioConfig("merge", 0.4, 11, warmup_s=20.0), tmp_path_factory.mktemp("fit")
    )
    scene = scene_from_source(load_source(summary.files.tracks), "merge-11")
    models = load_models(service_models_dir)
    detector = models.detectors["cusum"]
    pipeline = Pipeline(
        models.lstm, models.planner, detector, PipelineConfig(SwitchingConfig(Policy.E2E))
    )
    # half the models' bar: this short stream then has good and bad
    # e2e predictions both, hence true and false switches
    bad_ade_m = float(models.manifest["switch_threshold_m"]) / 2
    return models, scene, record_stream(pipeline, scene, bad_ade_m)


def _low_threshold(frames: list[RecordedFrame]) -> float:
    """A threshold that some agents' alarms cross: the 90th percentile of the statistics."""
    stats = np.concatenate([f.outstanding.statistic for f in frames])
    return float(np.quantile(stats[np.isfinite(stats)], 0.9))


def test_simulated_switches_are_the_pipelines_own(
    stream: tuple[ServiceModels, ReplayScene, list[RecordedFrame]],
) -> None:
    models, scene, frames = stream
    threshold = _low_threshold(frames)
    detector = models.detectors["cusum"]
    detector_at = type(detector).from_json(detector.to_json() | {"threshold": threshold})
    config = PipelineConfig(SwitchingConfig(start_on_plan_share=1.0))  # the detector's alone
    hybrid = Pipeline(models.lstm, models.planner, detector_at, config)
    hybrid.set_map(scene.name, scene.road_map)
    live = []
    for index in range(len(scene)):
        result = hybrid.process(scene.obs(0, index))
        live += [(0, s.agent_id, s.frame) for s in result.switches if s.to_source is Source.PLAN]
    assert len(live) >= 3, "the threshold should send some agents to the planner"

    outcome = simulate([frames], detector, threshold)
    assert list(outcome.switched) == live
    assert outcome.switches == len(live)
    # the recorded frames are the pipeline's: agents, frames and e2e verdicts
    assert [f.frame for f in frames] == [scene.frame_id(0, i) for i in range(len(scene))]
    assert all(set(f.bad.tolist()) <= {-1, 0, 1} for f in frames)
    assert any((f.bad == 1).any() for f in frames) and any((f.bad == 0).any() for f in frames)


def test_switches_and_false_alarms_fall_as_the_threshold_rises(
    stream: tuple[ServiceModels, ReplayScene, list[RecordedFrame]],
) -> None:
    models, _, frames = stream
    detector = models.detectors["cusum"]
    low = _low_threshold(frames)
    top = max(float(np.nanmax(f.outstanding.statistic, initial=-np.inf)) for f in frames)
    outcomes = [simulate([frames], detector, t) for t in (low, 0.5 * (low + top), top)]
    assert outcomes[0].switches > outcomes[1].switches >= outcomes[2].switches == 0
    assert outcomes[0].false_switches >= outcomes[1].false_switches >= outcomes[2].false_switches
    assert outcomes[2].switched_episodes == 0 and outcomes[2].delay_p50_s is None


def test_the_fit_meets_its_rate_and_a_looser_rate_lowers_the_threshold(
    stream: tuple[ServiceModels, ReplayScene, list[RecordedFrame]],
) -> None:
    models, _, frames = stream
    detector = models.detectors["cusum"]
    loose_rate = simulate([frames], detector, _low_threshold(frames)).false_alarms_per_agent_s
    assert loose_rate > 0
    strict = fit_threshold([frames], detector, rate_per_agent_s=loose_rate / 4)
    loose = fit_threshold([frames], detector, rate_per_agent_s=loose_rate)
    assert strict.false_alarms_per_agent_s <= loose_rate / 4
    assert loose.false_alarms_per_agent_s <= loose_rate
    assert loose.threshold <= strict.threshold
    # what the fit reports is what a simulation at its threshold gives
    again = simulate([frames], detector, loose.threshold)
    assert again.to_json() == loose.to_json()
    # a rate no stream reaches: the detector's own threshold, not a lower one
    assert fit_threshold([frames], detector, rate_per_agent_s=1e9).threshold == detector.threshold
    with pytest.raises(ValueError, match="rate must be > 0"):
        fit_threshold([frames], detector, rate_per_agent_s=0.0)


def test_the_trained_models_carry_stream_fitted_thresholds(service_models_dir: Path) -> None:
    manifest = json.loads((service_models_dir / "manifest.json").read_text())
    fit = manifest["detector_thresholds"]
    assert fit["fitted_on"] == ["merge-50", "roundabout-50"]
    models = load_models(service_models_dir)
    for name, detector in models.detectors.items():
        assert detector.threshold == fit["streams"][name]["threshold"]
        assert fit["streams"][name]["false_alarms_per_agent_s"] <= fit["false_alarms_per_agent_s"]
