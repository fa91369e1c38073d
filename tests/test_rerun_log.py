"""The service's Rerun recording, read back: `rerun rrd verify` on the file, then
its chunks (rerun.chunk.RrdReader) against the frames that were logged."""

from __future__ import annotations

import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr

from detectors.calibration import LEVELS, region_radius
from replay.files import OutputLock
from replay.maps import Boundary, RoadMap, Route
from replay.types import DEFAULT_BOX_M, AgentType
from service.bench.rerun import bench_rerun
from service.rerun_log import (
    AGENT_BOXES,
    AGENT_HISTORY,
    CV_WEIGHT,
    E2E_MEAN,
    E2E_STD,
    EVENTS,
    MAP_BOUNDARIES,
    MAP_ROUTES,
    MODES,
    PLAN_MEAN,
    PLAN_STD,
    PLAN_WEIGHT,
    TRUTH,
    FrameLog,
    RerunLog,
    box_outlines,
    scene_path,
)

RERUN_CLI = Path(sys.executable).parent / "rerun"
SCENE = "round about"  # a space: entity path parts are escaped
BASE = "/" + scene_path(SCENE)
N, F, H = 6, 30, 10
IDS = np.array([11, 12, 13, 14, 15, 16])
TYPES = ("car", "truck", "pedestrian", "bicycle", "car", "martian")  # last: unknown -> other
STAGES = ("validate", "lstm", "planner")

ROAD_MAP = RoadMap(
    name="tiny",
    boundaries=(
        Boundary("b0", "solid", np.array([[0.0, -2.0], [100.0, -2.0]])),
        Boundary("b1", "dashed", np.array([[0.0, 2.0], [50.0, 2.0], [100.0, 2.0]])),
    ),
    routes={
        "w->e": Route(
            "w->e", "w", "e", np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([10.0, 10.0])
        )
    },
)


def make_frame(k: int, *, plan_rows: tuple[int, ...] | None, truth: bool) -> FrameLog:
    """Frame k (1-based) of six agents, random but fixed. Agent index 2 has no e2e
    prediction and no score; agent index 4 has an unknown size and yaw; the
    first quarter of every history is unobserved. plan_rows: agents the planner
    ran for (None: no plan array at all)."""
    rng = np.random.default_rng(100 + k)
    xy = rng.uniform(0, 100, size=(N, 2))
    mean = xy[:, None] + np.cumsum(rng.normal(1.0, 0.2, size=(N, F, 2)), axis=1)
    std = rng.uniform(0.1, 2.0, size=(N, F, 2))
    mean[2] = np.nan
    std[2] = np.nan
    hist = xy[:, None] - np.cumsum(rng.normal(1.0, 0.2, size=(N, H, 2)), axis=1)[:, ::-1]
    hist[:, : H // 4] = np.nan
    length = np.array([4.5, 9.0, 0.7, 1.8, 0.0, 4.0])
    width = np.array([1.8, 2.6, 0.7, 0.6, 0.0, 1.9])
    yaw = rng.uniform(-math.pi, math.pi, size=N)
    yaw[4] = np.nan
    score = rng.normal(size=N)
    score[2] = np.nan
    plan = plan_std = None
    if plan_rows is not None:
        plan = np.full((N, F, 2), np.nan)
        plan_std = np.full((N, F, 2), np.nan)
        for i in plan_rows:
            plan[i] = mean[i] + 1.0 if i != 2 else xy[i] + 1.0
            plan_std[i] = 0.5
    return FrameLog(
        scene=SCENE,
        frame=100 + k,
        time_s=10.0 + 0.1 * k,
        agent_ids=IDS,
        agent_types=TYPES,
        xy_m=xy,
        yaw_rad=yaw,
        length_m=length,
        width_m=width,
        history_xy_m=hist,
        source=tuple("plan" if plan_rows and i in plan_rows else "e2e" for i in range(N)),
        e2e_mean_xy_m=mean,
        e2e_std_xy_m=std,
        plan_mean_xy_m=plan,
        plan_std_xy_m=plan_std,
        score=score,
        switch_events=("agent 11 -> plan (score 7.3)",) if k == 1 else (),
        stages_ms={s: 1.0 + k + j for j, s in enumerate(STAGES)},
        truth_xy_m=mean + 0.25 if truth else None,
        plan_weight=math.nan if plan_rows is None else 0.25 * k,
        cv_weight=math.nan if plan_rows is None else 0.1 * k,
        e2e_tail=None if k % 2 else np.linspace(0.0, 0.3, F),  # Gaussian in odd frames
        # modes in odd frames: two other ways of agent index 0, one of index 3
        mode_rows=np.array(MODE_ROWS) if k % 2 else None,
        mode_routes=MODE_ROUTES if k % 2 else (),
        mode_p=np.array(MODE_P) if k % 2 else None,
        mode_mean_xy_m=mean[list(MODE_ROWS)] + np.arange(1.0, 4.0)[:, None, None]
        if k % 2
        else None,
    )


MODE_ROWS, MODE_ROUTES, MODE_P = (0, 0, 3), ("w->n", "w->s", "w->n"), (0.3, 0.1, 0.45)


# Plan for agent 0 in frame 1, none in 2 (no array) and 3 (array, all NaN),
# agent 1 in frame 4; truth in frames 1, 3 and 4.
FRAMES = (
    make_frame(1, plan_rows=(0,), truth=True),
    make_frame(2, plan_rows=None, truth=False),
    make_frame(3, plan_rows=(), truth=True),
    make_frame(4, plan_rows=(1,), truth=True),
)


def write(path: Path, frames: tuple[FrameLog, ...] = FRAMES, **kwargs: Any) -> None:
    with RerunLog(save_path=path, recording_id="test", **kwargs) as log:
        log.log_map(SCENE, ROAD_MAP)
        for frame in frames:
            log.log_frame(frame)


class Contents:
    """The chunks of a recording by entity path: rows of (frame, data_time_ns,
    {component: value}) and the static components."""

    def __init__(self, path: Path) -> None:
        self.rows: dict[str, list[tuple[int, int, dict[str, Any]]]] = defaultdict(list)
        self.static: dict[str, dict[str, Any]] = defaultdict(dict)
        reader = rr.chunk.RrdReader(path)
        self.blueprints = reader.blueprints()
        # Every view of every blueprint sent: (class, name, origin, contents query).
        self.views: set[tuple[str, str, str, str]] = set()
        for store in self.blueprints:
            parts: dict[str, dict[str, Any]] = defaultdict(dict)
            for chunk in reader.stream(store=store):
                batch = chunk.to_record_batch()
                for name in batch.schema.names:
                    if name.startswith(("ViewBlueprint:", "ViewContents:")):
                        key = chunk.entity_path.removesuffix("/ViewContents")
                        parts[key][name] = batch.column(name)[0].as_py()
            for view in parts.values():
                self.views.add(
                    (
                        view["ViewBlueprint:class_identifier"][0],
                        view["ViewBlueprint:display_name"][0],
                        view["ViewBlueprint:space_origin"][0],
                        view["ViewContents:query"][0],
                    )
                )
        for chunk in reader.stream():
            table = chunk.to_record_batch().to_pydict()
            comps = [c for c in table if ":" in c and not c.startswith("rerun.")]
            for r in range(chunk.num_rows):
                values = {c: table[c][r] for c in comps if table[c][r] is not None}
                if chunk.is_static:
                    self.static[chunk.entity_path].update(values)
                else:
                    t = table["data_time"][r]
                    ns = t.value if hasattr(t, "value") else int(t.total_seconds() * 1e9)
                    self.rows[chunk.entity_path].append((table["frame"][r], ns, values))
        for rows in self.rows.values():
            rows.sort(key=lambda row: row[0])

    def at(self, entity: str, component: str) -> dict[int, Any]:
        """frame -> the component's value at that frame (frames without it absent)."""
        return {f: v[component] for f, _, v in self.rows[entity] if component in v}


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    write(path, scalar_batch_frames=3)  # one batch of three frames, one of one at close
    return path


@pytest.fixture(scope="module")
def contents(recording: Path) -> Contents:
    return Contents(recording)


def strips(value: list[list[list[float]]]) -> list[np.ndarray]:
    return [np.array(s, dtype=np.float64).reshape(-1, 2) for s in value]


def test_rrd_verify_accepts_the_file(recording: Path) -> None:
    done = subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(recording)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr


def test_every_entity_is_there(contents: Contents) -> None:
    for path in (MAP_BOUNDARIES, MAP_ROUTES):
        assert f"{BASE}/{path}" in contents.static
    for path in (AGENT_BOXES, AGENT_HISTORY, E2E_MEAN, E2E_STD, PLAN_MEAN, PLAN_STD, TRUTH, EVENTS):
        assert f"{BASE}/{path}" in contents.rows, path
    assert contents.static[BASE]  # the y flip


def test_blueprint_has_the_map_view_and_the_time_series(contents: Contents) -> None:
    assert ("2D", SCENE, "/scenes", f"{BASE}/**") in contents.views
    assert ("TimeSeries", "detector scores", "/scenes", "$origin/**") in contents.views
    assert ("TimeSeries", "latency (ms)", "/latency", "$origin/**") in contents.views
    assert ("TextLog", "switch events", "/scenes", "$origin/**") in contents.views


def test_map_is_static_and_whole(contents: Contents) -> None:
    boundaries = strips(contents.static[f"{BASE}/{MAP_BOUNDARIES}"]["LineStrips2D:strips"])
    assert [len(b) for b in boundaries] == [2, 3]
    np.testing.assert_allclose(boundaries[1], ROAD_MAP.boundaries[1].xy_m)
    routes = contents.static[f"{BASE}/{MAP_ROUTES}"]
    assert routes["LineStrips2D:labels"] == ["w->e"]


def test_time_columns_are_the_data_timestamps(contents: Contents) -> None:
    rows = contents.rows[f"{BASE}/{AGENT_BOXES}"]
    assert [f for f, _, _ in rows] == [fr.frame for fr in FRAMES]
    assert [ns for _, ns, _ in rows] == [round(fr.time_s * 1e9) for fr in FRAMES]


def test_one_box_per_agent_with_labels_and_classes(contents: Contents) -> None:
    boxes = contents.at(f"{BASE}/{AGENT_BOXES}", "LineStrips2D:strips")
    labels = contents.at(f"{BASE}/{AGENT_BOXES}", "LineStrips2D:labels")
    classes = contents.at(f"{BASE}/{AGENT_BOXES}", "LineStrips2D:class_ids")
    for fr in FRAMES:
        got = strips(boxes[fr.frame])
        assert len(got) == N
        want = box_outlines(fr.xy_m, fr.yaw_rad, fr.length_m, fr.width_m, fr.agent_types)
        np.testing.assert_allclose(np.stack(got), want, atol=1e-4)
        assert [lab.split()[0] for lab in labels[fr.frame]] == [str(i) for i in IDS]
        assert ("(plan)" in labels[fr.frame][0]) == (fr.source[0] == "plan")
        assert classes[fr.frame][-1] == list(AgentType).index(AgentType.OTHER)


def test_histories_keep_only_observed_points(contents: Contents) -> None:
    history = contents.at(f"{BASE}/{AGENT_HISTORY}", "LineStrips2D:strips")
    for fr in FRAMES:
        got = strips(history[fr.frame])
        assert len(got) == N
        for i in range(N):
            np.testing.assert_allclose(got[i], fr.history_xy_m[i, H // 4 :], atol=1e-4)


def test_e2e_strips_and_uncertainty_match_the_inputs(contents: Contents) -> None:
    means = contents.at(f"{BASE}/{E2E_MEAN}", "LineStrips2D:strips")
    centers = contents.at(f"{BASE}/{E2E_STD}", "Ellipses2D:centers")
    half = contents.at(f"{BASE}/{E2E_STD}", "Ellipses2D:half_sizes")
    with_pred = [0, 1, 3, 4, 5]  # index 2 has a NaN row
    for fr in FRAMES:
        assert fr.e2e_mean_xy_m is not None and fr.e2e_std_xy_m is not None
        got = strips(means[fr.frame])
        assert len(got) == len(with_pred)
        for strip, i in zip(got, with_pred):
            np.testing.assert_allclose(strip, fr.e2e_mean_xy_m[i], atol=1e-4)
        steps = np.arange(4, F, 5)  # STD_STEPS
        np.testing.assert_allclose(
            np.array(centers[fr.frame]),
            fr.e2e_mean_xy_m[with_pred][:, steps].reshape(-1, 2),
            atol=1e-4,
        )
        # the 1-sigma region: the std times the 68.27 % radius of the step's tail
        tail = np.zeros(F) if fr.e2e_tail is None else fr.e2e_tail
        radius = np.array([region_radius(LEVELS[0], float(tail[j])) for j in steps])
        want = fr.e2e_std_xy_m[with_pred][:, steps] * radius[None, :, None]
        np.testing.assert_allclose(np.array(half[fr.frame]), want.reshape(-1, 2), rtol=1e-6)
        if fr.e2e_tail is not None:  # a t's 1-sigma region is tighter than its std's Gaussian's
            gaussian = fr.e2e_std_xy_m[with_pred][:, steps[-1]] * region_radius(LEVELS[0])
            drawn = np.array(half[fr.frame]).reshape(len(with_pred), -1, 2)[:, -1]
            assert np.all(drawn < gaussian)


def test_plan_only_where_given_and_cleared_after(contents: Contents) -> None:
    plans = contents.at(f"{BASE}/{PLAN_MEAN}", "LineStrips2D:strips")
    assert sorted(plans) == [101, 104]
    assert FRAMES[0].plan_mean_xy_m is not None and FRAMES[3].plan_mean_xy_m is not None
    np.testing.assert_allclose(strips(plans[101])[0], FRAMES[0].plan_mean_xy_m[0], atol=1e-4)
    np.testing.assert_allclose(strips(plans[104])[0], FRAMES[3].plan_mean_xy_m[1], atol=1e-4)
    # Frame 102 clears the plan of 101 (and nothing is logged again in 103).
    assert sorted(contents.at(f"{BASE}/{PLAN_MEAN}", "Clear:is_recursive")) == [102]
    assert sorted(contents.at(f"{BASE}/{PLAN_STD}", "Ellipses2D:centers")) == [101, 104]


def test_modes_drawn_with_their_probability_and_cleared_after(contents: Contents) -> None:
    drawn = contents.at(f"{BASE}/{MODES}", "LineStrips2D:strips")
    labels = contents.at(f"{BASE}/{MODES}", "LineStrips2D:labels")
    colors = contents.at(f"{BASE}/{MODES}", "LineStrips2D:colors")
    assert sorted(drawn) == [101, 103]
    for fr in (FRAMES[0], FRAMES[2]):
        assert fr.mode_mean_xy_m is not None
        got = strips(drawn[fr.frame])
        assert len(got) == len(MODE_ROWS)
        for strip, want in zip(got, fr.mode_mean_xy_m):
            np.testing.assert_allclose(strip, want, atol=1e-4)
        assert [lab.split() for lab in labels[fr.frame]] == [
            [str(IDS[r]), route, f"{p:.2f}"] for r, route, p in zip(MODE_ROWS, MODE_ROUTES, MODE_P)
        ]
        alpha = [c & 0xFF for c in colors[fr.frame]]  # packed RGBA
        assert np.argsort(alpha).tolist() == np.argsort(MODE_P).tolist()
    assert sorted(contents.at(f"{BASE}/{MODES}", "Clear:is_recursive")) == [102, 104]


def test_truth_only_when_known(contents: Contents) -> None:
    truth = contents.at(f"{BASE}/{TRUTH}", "LineStrips2D:strips")
    assert sorted(truth) == [101, 103, 104]
    assert sorted(contents.at(f"{BASE}/{TRUTH}", "Clear:is_recursive")) == [102]
    assert FRAMES[2].truth_xy_m is not None
    np.testing.assert_allclose(strips(truth[103])[0], FRAMES[2].truth_xy_m[0], atol=1e-4)


def test_a_frame_without_agents_clears_the_scene(tmp_path: Path) -> None:
    empty = replace(
        FRAMES[0],
        frame=200,
        time_s=20.0,
        agent_ids=IDS[:0],
        agent_types=(),
        xy_m=np.zeros((0, 2)),
        yaw_rad=np.zeros(0),
        length_m=np.zeros(0),
        width_m=np.zeros(0),
        history_xy_m=np.zeros((0, H, 2)),
        source=(),
        e2e_mean_xy_m=None,
        e2e_std_xy_m=None,
        plan_mean_xy_m=None,
        plan_std_xy_m=None,
        score=np.zeros(0),
        switch_events=(),
        truth_xy_m=None,
        mode_rows=None,
        mode_routes=(),
        mode_p=None,
        mode_mean_xy_m=None,
    )
    write(tmp_path / "e.rrd", (FRAMES[0], empty))
    got = Contents(tmp_path / "e.rrd")
    drawn = (AGENT_BOXES, AGENT_HISTORY, E2E_MEAN, E2E_STD, PLAN_MEAN, PLAN_STD, TRUTH, MODES)
    for path in drawn:
        assert sorted(got.at(f"{BASE}/{path}", "Clear:is_recursive")) == [200], path


def test_switch_event_text(contents: Contents) -> None:
    assert contents.at(f"{BASE}/{EVENTS}", "TextLog:text") == {
        101: ["agent 11 -> plan (score 7.3)"]
    }


def test_scores_per_agent_finite_only(contents: Contents) -> None:
    for i, agent in enumerate(IDS):
        series = contents.at(f"{BASE}/agents/{agent}/score", "Scalars:scalars")
        if i == 2:
            assert series == {}
            continue
        assert series == {fr.frame: [pytest.approx(fr.score[i])] for fr in FRAMES}


def test_the_blend_shares_of_frames_that_have_them(contents: Contents) -> None:
    for path, share in ((PLAN_WEIGHT, "plan_weight"), (CV_WEIGHT, "cv_weight")):
        series = contents.at(f"{BASE}/{path}", "Scalars:scalars")
        weights = {fr.frame: getattr(fr, share) for fr in FRAMES}
        weighted = {f: [pytest.approx(w)] for f, w in weights.items() if math.isfinite(w)}
        assert series == weighted and 0 < len(weighted) < len(FRAMES), path


def test_latency_per_stage(contents: Contents) -> None:
    escaped = rr.escape_entity_path_part(SCENE)
    for stage in STAGES:
        series = contents.at(f"/latency/{escaped}/{stage}_ms", "Scalars:scalars")
        assert series == {fr.frame: [fr.stages_ms[stage]] for fr in FRAMES}


BOX_CASES = {
    # xy, yaw, length, width, type -> front middle, front left, centre
    "east": ((10.0, 5.0), 0.0, 4.0, 2.0, "car", (12.0, 5.0), (12.0, 6.0), (10.0, 5.0)),
    "north": ((10.0, 5.0), math.pi / 2, 4.0, 2.0, "car", (10.0, 7.0), (9.0, 7.0), (10.0, 5.0)),
    "unknown size": ((0.0, 0.0), 0.0, 0.0, 0.0, "truck", (4.0, 0.0), (4.0, 1.25), (0.0, 0.0)),
    # Unknown yaw: axis aligned, no tick (the last point repeats the front middle).
    "unknown yaw": ((0.0, 0.0), math.nan, 2.0, 2.0, "car", (1.0, 0.0), (1.0, 1.0), (1.0, 0.0)),
}


@pytest.mark.parametrize("case", BOX_CASES.values(), ids=BOX_CASES.keys())
def test_box_outline_geometry(case: tuple[Any, ...]) -> None:
    xy, yaw, length, width, kind, front, front_left, last = case
    out = box_outlines(
        np.array([xy]), np.array([yaw]), np.array([length]), np.array([width]), [kind]
    )
    assert out.shape == (1, 7, 2)
    np.testing.assert_allclose(out[0, 0], front, atol=1e-12)
    np.testing.assert_allclose(out[0, 1], front_left, atol=1e-12)
    np.testing.assert_allclose(out[0, 5], out[0, 0])  # closed
    np.testing.assert_allclose(out[0, 6], last, atol=1e-12)
    assert DEFAULT_BOX_M[AgentType.TRUCK] == (8.0, 2.5)


def test_close_is_idempotent_and_final(tmp_path: Path) -> None:
    log = RerunLog(save_path=tmp_path / "a.rrd")
    log.log_frame(FRAMES[0])
    log.close()
    log.close()
    assert log.closed
    with pytest.raises(RuntimeError, match="closed"):
        log.log_frame(FRAMES[1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.rrd"]


def test_missing_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"folder .*nowhere does not exist"):
        RerunLog(save_path=tmp_path / "nowhere" / "a.rrd")
    with pytest.raises(ValueError, match="save_path"):
        RerunLog()
    with pytest.raises(ValueError, match="rerun\\+http"):
        RerunLog(connect_url="http://127.0.0.1:9876")
    assert list(tmp_path.iterdir()) == []


def test_a_file_under_its_final_name_is_complete(tmp_path: Path) -> None:
    final = tmp_path / "live.rrd"
    log = RerunLog(save_path=final)
    for frame in FRAMES:
        log.log_frame(frame)
    log.flush()
    assert not final.exists()
    # the part file, and the lock held while it is written
    names = {p.name for p in tmp_path.iterdir()}
    assert ".live.rrd.lock" in names and len(names) == 2
    (part,) = names - {".live.rrd.lock"}
    assert re.fullmatch(r"\.live\.rrd\..+\.part", part)
    log.close()
    assert [p.name for p in tmp_path.iterdir()] == ["live.rrd"]


def test_a_crash_leaves_only_the_part_file(tmp_path: Path) -> None:
    script = (
        "import os, sys\n"
        "from pathlib import Path\n"
        "from service.bench.rerun import synthetic_frames\n"
        "from service.rerun_log import RerunLog\n"
        "log = RerunLog(save_path=Path(sys.argv[1]))\n"
        "for f in synthetic_frames(5, 20): log.log_frame(f)\n"
        "os._exit(3)\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script, str(tmp_path / "x.rrd")],
        capture_output=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode == 3, done.stderr
    # the part file, and the dead writer's lock file (freed with the process)
    names = {p.name for p in tmp_path.iterdir()}
    assert ".x.rrd.lock" in names and len(names) == 2, names
    assert next(iter(names - {".x.rrd.lock"})).endswith(".part"), names
    OutputLock(tmp_path / "x.rrd").release()


def test_two_logs_side_by_side(tmp_path: Path) -> None:
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    with RerunLog(save_path=a) as log_a, RerunLog(save_path=b) as log_b:
        log_a.log_frame(FRAMES[0])
        log_b.log_frame(replace(FRAMES[1], scene="other"))
    assert set(Contents(a).rows) >= {f"{BASE}/{AGENT_BOXES}"}
    got_b = Contents(b).rows
    assert f"{BASE}/{AGENT_BOXES}" not in got_b
    assert f"/{scene_path('other')}/{AGENT_BOXES}" in got_b


FRAME_ERRORS = {
    "xy": ({"xy_m": np.zeros((N, 3))}, "xy_m has shape"),
    "history": ({"history_xy_m": np.zeros((N, 2))}, "history_xy_m"),
    "types": ({"agent_types": ("car",)}, "agent_types has 1"),
    "source": ({"source": ("e2e",) * (N - 1) + ("lstm",)}, "unknown source 'lstm'"),
    "std alone": ({"plan_mean_xy_m": None}, "both given or both None"),
    "plan shape": ({"plan_std_xy_m": np.zeros((N, F - 1, 2))}, "shapes differ"),
    "time": ({"time_s": math.nan}, "time_s must be finite"),
    "mode agent": ({"mode_rows": np.array([0, 0, N])}, "modes want rows"),
    "mode p": ({"mode_p": np.array([0.5])}, "modes want rows"),
}


@pytest.mark.parametrize("change", FRAME_ERRORS.values(), ids=FRAME_ERRORS.keys())
def test_frame_log_rejects_bad_shapes(change: tuple[dict[str, Any], str]) -> None:
    fields, message = change
    with pytest.raises(ValueError, match=re.escape(message)):
        replace(FRAMES[0], **fields)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # as `rerun --save` writes it
def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def test_live_viewer_receives_the_frames(tmp_path: Path) -> None:
    """A rerun server standing in for the viewer (`rerun --save`) gets the frames
    over gRPC; what it saved is read back."""
    import rerun_cli

    binary = Path(rerun_cli.__file__).parent / "rerun"
    port = _free_port()
    saved = tmp_path / "viewer.rrd"
    server = subprocess.Popen(
        [str(binary), "--port", str(port), "--save", str(saved)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        # SIGINT as a shell gives it, whatever an earlier test in this process
        # left ignored or blocked (a long full run once left the server deaf to it)
        preexec_fn=_default_sigint,
    )

    def received() -> bool:
        try:
            got = Contents(saved)
        except (OSError, ValueError, RuntimeError):  # not there yet, or mid-write
            return False
        return len(got.at(f"{BASE}/{AGENT_BOXES}", "LineStrips2D:strips")) == len(FRAMES)

    try:
        assert server.stderr is not None
        for line in server.stderr:  # wait for the server to listen
            if "Listening for gRPC" in line:
                break
        else:
            pytest.fail("rerun server did not start")
        threading.Thread(target=server.stderr.read, daemon=True).start()  # keep it drained
        with RerunLog(connect_url=f"rerun+http://127.0.0.1:{port}/proxy") as log:
            log.log_map(SCENE, ROAD_MAP)
            for frame in FRAMES:
                log.log_frame(frame)
        # close() returns once the server has everything; the server writes its
        # file a moment later (and drops what it has not written on SIGINT).
        deadline = time.monotonic() + 10.0
        while not received() and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:  # what it had written is checked below
            server.kill()
            server.wait(timeout=10)
    got = Contents(saved)
    boxes = got.at(f"{BASE}/{AGENT_BOXES}", "LineStrips2D:strips")
    assert sorted(boxes) == [fr.frame for fr in FRAMES]
    assert f"{BASE}/{MAP_BOUNDARIES}" in got.static
    assert len(got.at(f"{BASE}/agents/11/score", "Scalars:scalars")) == len(FRAMES)


def test_bench_runs() -> None:
    assert 0 < bench_rerun(agents=5, frames=10) < 1000
