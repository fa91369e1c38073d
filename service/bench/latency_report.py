"""What the latency benchmark (service.bench.latency) makes of a run: statistics,
targets, the printed table, JSON and PNG.

Measured per prediction received: end to end = receipt - obs t_send_ns
(encoding, transport, queue, pipeline, publication, transport back); obs
transit = t_recv_ns - t_send_ns (encoding and transport); the service's stages
(stages_ms: queue = receipt -> the worker takes it, intake = plans installed,
decoding and checks, routes, tracks, detector, lstm, cv (the Kalman predictions
of the agents without an e2e one), policy, plans, calibration, service =
receive -> publish); pred transit = receipt - t_pub_ns (encoding the prediction and
transport); the age of the newest prediction: the newest frame sent by then
minus the predicted frame, in frames and in send time. Counters come from the
service's final status: every observation it received (frames_in) is
predicted, skipped, rejected or lost to an internal error (counted), so "no
observation lost" is frames_in == frames sent.
"""

from __future__ import annotations

import bisect
import json
from collections import Counter
from dataclasses import asdict, dataclass
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from service.stats import percentiles

if TYPE_CHECKING:
    from replay.stream.scene import ReplayScene
    from service.bench.latency_config import LatencyConfig

STAGES: Final = ("queue", "intake", "tracks", "detector", "lstm", "policy", "plans", "service")
# Benchmark targets: ratios to the echo, absolute p99, freshness.
TARGET_P50_RATIO: Final = 4.0
TARGET_P99_RATIO: Final = 5.0
TARGET_P99_MS: Final = 10.0
TARGET_AGE_FRAMES: Final = 2
TARGET_QUEUE_P99_MS: Final = 2.0  # no frame waits for a solve
TARGET_STAGE_P50_MS: Final = 0.5  # each of TARGET_STAGES, for 50 agents
TARGET_STAGES: Final = ("tracks", "detector", "policy")
NS_PER_MS: Final = 1_000_000


@dataclass
class Sent:
    """A frame sent: its id, send time (time.time_ns) and payload size."""

    frame: int
    t_send_ns: int
    nbytes: int


def _ratio(a: float | int | None, b: float | int | None) -> float | None:
    return None if a is None or b is None or b <= 0 else float(a) / float(b)


def analyse(
    config: LatencyConfig,
    scene: ReplayScene,
    sent: list[Sent],
    echo_sent: list[Sent],
    preds: list[tuple[int, bytes]],
    echoes: list[tuple[int, bytes]],
    measured_from: int,
    status: dict[str, Any] | None,
    echo_status: dict[str, Any] | None,
    timings: dict[str, float],
) -> dict[str, Any]:
    """The result of a run (module docstring) from what was sent, the (receipt
    time, payload) of every prediction and echo received, the service's and the
    echo's final status and the phases' timings."""
    from replay.stream.wire import decode_obs, decode_pred

    send_times = [s.t_send_ns for s in sent]
    frame_ids = [s.frame for s in sent]
    t_send_of = {s.frame: s.t_send_ns for s in sent}
    e2e: list[float] = []
    transit_in: list[float] = []
    transit_out: list[float] = []
    age_frames: list[int] = []
    age_ms: list[float] = []
    stages: dict[str, list[float]] = {}
    sources: dict[str, list[int]] = {s: [] for s in ("e2e", "plan", "cv")}
    predicted: set[int] = set()
    for t_r, payload in preds:
        pred = decode_pred(payload)
        predicted.add(pred.frame)
        if pred.frame < measured_from:
            continue
        e2e.append((t_r - pred.t_send_ns) / NS_PER_MS)
        transit_in.append((pred.t_recv_ns - pred.t_send_ns) / NS_PER_MS)
        transit_out.append((t_r - pred.t_pub_ns) / NS_PER_MS)
        for name, value in pred.stages_ms.items():
            stages.setdefault(name, []).append(value)
        by_source: Counter[str] = Counter(pred.sources)
        for name, values in sources.items():
            values.append(by_source[name])
        newest = bisect.bisect_right(send_times, t_r) - 1
        if newest >= 0:
            age_frames.append(frame_ids[newest] - pred.frame)
            age_ms.append((send_times[newest] - t_send_of.get(pred.frame, t_r)) / NS_PER_MS)
    echo_ms = []
    for t_r, payload in echoes:
        obs = decode_obs(payload)
        if obs.frame >= measured_from:
            echo_ms.append((t_r - obs.t_send_ns) / NS_PER_MS)
    measured_sent = [s for s in sent if s.frame >= measured_from]
    measured_echo = [s for s in echo_sent if s.frame >= measured_from]
    frames_in = None if status is None else status["frames_in"]
    rejected = {} if status is None else dict(status["rejected"])
    e2e_stats, echo_stats = percentiles(e2e), percentiles(echo_ms)
    stage_stats = {
        name: percentiles(stages[name]) for name in (*STAGES, *sorted(stages)) if name in stages
    }
    age = {"frames": percentiles(age_frames), "ms": percentiles(age_ms)}
    counts = {
        "frames_sent": len(sent),
        "frames_sent_measured": len(measured_sent),
        "frames_in": frames_in,
        "frames_predicted": None if status is None else status["frames_predicted"],
        "frames_skipped": None if status is None else status["frames_skipped"],
        "rejected": rejected,
        "internal_errors": None if status is None else status["counters"].get("internal_errors", 0),
        "unprocessed_at_exit": None
        if status is None
        else status["counters"].get("unprocessed_at_exit", 0),
        "preds_received": len(preds),
        "preds_received_measured": len(e2e),
        "sent_frames_not_predicted": len(set(frame_ids) - predicted),
        # of them in the measured window (the rest fell in the lead-in: start-up)
        "measured_frames_not_predicted": len({s.frame for s in measured_sent} - predicted),
        "echo_sent": len(measured_echo),
        "echo_received": len(echo_ms),
        "echoed_by_child": None if echo_status is None else echo_status.get("echoed"),
    }
    ratio_p50 = _ratio(e2e_stats["p50"], echo_stats["p50"])
    ratio_p99 = _ratio(e2e_stats["p99"], echo_stats["p99"])
    no_loss = frames_in is not None and frames_in == len(sent)
    age_max = age["frames"]["max"]
    targets = {
        "p50_ratio": {
            "target": TARGET_P50_RATIO,
            "value": ratio_p50,
            "met": ratio_p50 is not None and ratio_p50 <= TARGET_P50_RATIO,
        },
        "p99_ratio": {
            "target": TARGET_P99_RATIO,
            "value": ratio_p99,
            "met": ratio_p99 is not None and ratio_p99 <= TARGET_P99_RATIO,
        },
        "p99_ms": {
            "target": TARGET_P99_MS,
            "value": e2e_stats["p99"],
            "met": e2e_stats["p99"] is not None and e2e_stats["p99"] <= TARGET_P99_MS,
        },
        "age_frames": {
            "target": TARGET_AGE_FRAMES,
            "value": age_max,
            "met": age_max is not None and age_max < TARGET_AGE_FRAMES,
        },
        "no_observation_lost": {"target": True, "value": no_loss, "met": no_loss},
        "queue_p99_ms": _at_most(stage_stats.get("queue", {}).get("p99"), TARGET_QUEUE_P99_MS),
        "no_frame_skipped": {  # in the measured window; the lead-in's are reported
            "target": 0,
            "value": counts["measured_frames_not_predicted"],
            "met": counts["measured_frames_not_predicted"] == 0,
        },
        **{
            f"{name}_p50_ms": _at_most(stage_stats.get(name, {}).get("p50"), TARGET_STAGE_P50_MS)
            for name in TARGET_STAGES
        },
    }
    service_window = {} if status is None else status.get("latency_ms", {})
    planner = {
        "solve_ms": service_window.get("planner"),
        "plan_wait_frames": service_window.get("plan_wait_frames"),
        "restarts": None if status is None else status["counters"].get("planner_restarts", 0),
        "plans_solved": None if status is None else status["counters"].get("plans_solved", 0),
    }
    after_publish = {
        name: service_window.get(key)
        for name, key in (
            ("total", "after_publish"),
            ("plan_job", "after_publish_plan_job"),
            ("learn", "after_publish_learn"),
            ("record", "after_publish_record"),
        )
    }
    per_frame = [len(scene.obs(0, i)) for i in range(len(scene))]
    payload_bytes = [s.nbytes for s in measured_sent] or [s.nbytes for s in sent]
    return {
        "version": 1,
        "kind": "latency",
        "config": {k: _plain(v) for k, v in asdict(config).items()},
        "scene": {
            "agents_per_frame": {"min": int(min(per_frame)), "max": int(max(per_frame))},
            "pieces": len(scene.tracks),
            "routes": len(scene.road_map.routes),
            "frames_lead_in": config.lead_in_frames,
            "frames_measured": config.measured_frames,
            "payload_bytes_p50": float(np.median(payload_bytes)) if payload_bytes else None,
        },
        "e2e_ms": e2e_stats,
        "echo_ms": echo_stats,
        "ratio": {"p50": ratio_p50, "p99": ratio_p99},
        "after_publish_ms": after_publish,
        "stages_ms": {
            "obs_transit": percentiles(transit_in),
            **stage_stats,
            "pred_transit": percentiles(transit_out),
        },
        "age_of_newest_prediction": age,
        "agents_by_source": {name: percentiles(v) for name, v in sources.items()},
        "counts": counts,
        "throughput": _throughput(len(measured_sent), timings),
        "planner": planner,
        "targets": targets,
        "timings_s": timings,
        "service_status": status,
        "samples": {
            "e2e_ms": [round(v, 4) for v in e2e],
            "echo_ms": [round(v, 4) for v in echo_ms],
        },
    }


def _at_most(value: float | None, target: float) -> dict[str, Any]:
    return {"target": target, "value": value, "met": value is not None and value <= target}


def _throughput(frames: int, timings: dict[str, float]) -> dict[str, float | None]:
    """How fast the measured frames went out, and were served: sent until the
    last one's prediction was received."""
    send, drain = timings.get("send"), timings.get("drain")
    return {
        "send_s": send,
        "send_to_last_prediction_s": None if send is None or drain is None else send + drain,
        "frames_per_s_sent": None if not send else frames / send,
        "frames_per_s_served": None if send is None or not drain else frames / (send + drain),
    }


# ----------------------------------------------------------------------- output


def _ms(value: float | int | None, width: int = 8) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}.2f}"


def format_table(result: dict[str, Any]) -> str:
    """The printed summary of a result."""
    c, counts = result["config"], result["counts"]
    speed = "as fast as possible" if c["speed"] == 0 else f"{10 * c['speed']:g} Hz"
    lines = [
        f"latency: {c['agents']} agents at {speed} for {c['seconds']:g} s "
        f"(+{c['lead_in_s']:g} s lead-in, not measured), policy {c['policy']} ({c['detector']}), "
        f"{c['planner_agents']} agents held on the planner; "
        f"obs payload {result['scene']['payload_bytes_p50'] or 0:.0f} B",
        f"  {'ms':<22}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}{'n':>7}",
    ]
    for label, stats in (("end to end", result["e2e_ms"]), ("bare zenoh echo", result["echo_ms"])):
        lines.append(
            f"  {label:<22}{_ms(stats['p50'])}{_ms(stats['p90'])}{_ms(stats['p99'])}"
            f"{_ms(stats['max'])}{stats['n']:>7}"
        )
    r = result["ratio"]
    lines.append(f"  {'e2e / echo':<22}{_ratio_text(r['p50'])}{'':>8}{_ratio_text(r['p99'])}")
    lines.append(f"  stages (ms){'':<11}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}")
    labels = {
        "obs_transit": "obs send -> receive",
        "service": "service recv -> pub",
        "pred_transit": "pred encode + transit",
        "queue": "queue (recv->worker)",
        "intake": "intake plans+decode",
    }
    for name, stats in result["stages_ms"].items():
        lines.append(
            f"    {labels.get(name, name):<20}{_ms(stats['p50'])}{_ms(stats['p90'])}"
            f"{_ms(stats['p99'])}{_ms(stats['max'])}"
        )
    planner = result.get("planner", {})
    solve, wait = planner.get("solve_ms"), planner.get("plan_wait_frames")
    if solve:
        lines.append(
            f"  planner (own process, off the frame path): {_count(planner['plans_solved'])} "
            f"plans, requests + solve p50 {_ms(solve['p50'], 0)} / p90 {_ms(solve['p90'], 0)} ms; "
            + (
                f"a switch published from the planner after p50 {_count(wait['p50'])} "
                f"(max {_count(wait['max'])}) frames; "
                if wait
                else ""
            )
            + f"restarts {_count(planner['restarts'])}"
        )
    after = result.get("after_publish_ms") or {}
    if after.get("total"):
        lines.append(
            "  worker busy after each publication (a frame arriving meanwhile queues), "
            "p50 / p99 / max ms: "
            + "; ".join(
                f"{name} {_ms(s['p50'], 0)} / {_ms(s['p99'], 0)} / {_ms(s['max'], 0)}"
                for name, s in after.items()
                if s
            )
        )
    by_source = result["agents_by_source"]
    lines.append(
        "  agents per prediction: "
        + ", ".join(
            f"{name} p50 {_count(s['p50'])} (max {_count(s['max'])})"
            for name, s in by_source.items()
        )
    )
    lines.append(
        f"  frames: sent {counts['frames_sent']}, received by the service "
        f"{_count(counts['frames_in'])}, predicted {_count(counts['frames_predicted'])}, "
        f"skipped {_count(counts['frames_skipped'])} "
        f"({counts['measured_frames_not_predicted']} of the {counts['frames_sent_measured']} "
        "measured not predicted), rejected "
        f"{counts['rejected'] or 'none'}, internal errors {_count(counts['internal_errors'])}; "
        f"predictions received {counts['preds_received']}; "
        f"echoes {counts['echo_received']}/{counts['echo_sent']}"
    )
    rate = result["throughput"]
    if c["speed"] == 0 and rate["send_to_last_prediction_s"] is not None:
        lines.append(
            f"  {counts['frames_sent_measured']} frames sent in {rate['send_s']:.3f} s "
            f"({rate['frames_per_s_sent']:.0f}/s); the last one predicted "
            f"{rate['send_to_last_prediction_s']:.2f} s after the first was sent: "
            f"{rate['frames_per_s_served']:.0f} frames/s through the service"
        )
    age = result["age_of_newest_prediction"]
    lines.append(
        f"  age of the newest prediction (frames): p50 {_count(age['frames']['p50'])}, "
        f"p99 {_count(age['frames']['p99'])}, max {_count(age['frames']['max'])}; "
        f"(send time, ms) p99 {_ms(age['ms']['p99'], 0)}, max {_ms(age['ms']['max'], 0)}"
    )
    t = result["targets"]
    lines.append(
        "  targets (benchmark): "
        + "; ".join(
            f"{text} {'met' if t[key]['met'] else 'NOT met'}"
            for key, text in (
                ("p50_ratio", f"p50 <= {TARGET_P50_RATIO:g}x echo"),
                ("p99_ratio", f"p99 <= {TARGET_P99_RATIO:g}x echo"),
                ("p99_ms", f"p99 <= {TARGET_P99_MS:g} ms"),
                ("age_frames", f"age < {TARGET_AGE_FRAMES} frames"),
                ("no_observation_lost", "no observation lost"),
                ("queue_p99_ms", f"queue p99 <= {TARGET_QUEUE_P99_MS:g} ms"),
                ("no_frame_skipped", "no frame skipped"),
                *(
                    (f"{name}_p50_ms", f"{name} p50 <= {TARGET_STAGE_P50_MS:g} ms")
                    for name in TARGET_STAGES
                ),
            )
        )
    )
    for name in result.get("files", []):
        lines.append(f"  wrote {name}")
    return "\n".join(lines)


def _ratio_text(value: float | None) -> str:
    return f"{'-':>8}" if value is None else f"{value:7.2f}x"


def _count(value: float | int | None) -> str:
    return "-" if value is None else f"{value:g}"


def _plain(value: Any) -> Any:
    """A config value as JSON shows it: paths as strings, enums by value."""
    if isinstance(value, Path):
        return str(value)
    return value.value if isinstance(value, Enum) else value


def json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON: {type(value).__name__}")


def write_outputs(result: dict[str, Any], out: Path, stem: str) -> list[str]:
    """OUT/STEM.json and OUT/STEM.png, each written under a temporary name and
    renamed; returns their paths."""
    from replay.files import atomic_write_text

    json_path, png_path = out / f"{stem}.json", out / f"{stem}.png"
    _write_png(result, png_path)
    doc = dict(result, files=[str(json_path), str(png_path)])
    atomic_write_text(json_path, json.dumps(doc, indent=1, default=json_default) + "\n")
    return [str(json_path), str(png_path)]


def _write_png(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from service.offline.figures import save_png

    e2e = np.asarray(result["samples"]["e2e_ms"], float)
    echo = np.asarray(result["samples"]["echo_ms"], float)
    fig, (ax, bars) = plt.subplots(1, 2, figsize=(11, 4.2), width_ratios=(3, 2))
    values = np.r_[e2e, echo]
    values = values[values > 0]
    if values.size:
        bins = np.geomspace(values.min() * 0.9, values.max() * 1.1, 60)
        for sample, colour, label, key in (
            (e2e, "#f28e2b", "end to end", "e2e_ms"),
            (echo, "#4e79a7", "bare Zenoh echo", "echo_ms"),
        ):
            stats = result[key]
            ax.hist(
                sample[sample > 0],
                bins=bins,
                histtype="step",
                lw=1.5,
                color=colour,
                label=f"{label}: p50 {_ms(stats['p50'], 0)}, p99 {_ms(stats['p99'], 0)} ms",
            )
            for q, style in (("p50", "--"), ("p99", ":")):
                if stats[q] is not None:
                    ax.axvline(stats[q], color=colour, ls=style, lw=1)
        ax.set_xscale("log")
    c = result["config"]
    ax.set_xlabel("latency (ms), obs send -> receipt")
    ax.set_ylabel("frames")
    ax.set_title(
        f"{c['agents']} agents, speed {c['speed']:g}, {c['planner_agents']} on the planner"
    )
    ax.legend(fontsize=8)
    names = list(result["stages_ms"])
    p50 = [result["stages_ms"][n]["p50"] or 0.0 for n in names]
    p99 = [result["stages_ms"][n]["p99"] or 0.0 for n in names]
    y = np.arange(len(names))
    bars.barh(y + 0.2, p99, height=0.4, color="#bab0ac", label="p99")
    bars.barh(y - 0.2, p50, height=0.4, color="#59a14f", label="p50")
    bars.set_yticks(y, names, fontsize=8)
    bars.invert_yaxis()
    bars.set_xlabel("ms")
    bars.set_title("per stage")
    bars.legend(fontsize=8)
    fig.tight_layout()
    try:
        save_png(fig, path)
    finally:
        plt.close(fig)
