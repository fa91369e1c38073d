"""`hybrid-predict data inspect|stats`: JSON lines per file, exit 1 when any file is bad."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import service.cli
from service.cli import main

GOOD = (
    "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
    + "".join(
        f"1,{f},{100 * f},car,{1.0 * f:.3f},0.000,10.000,0.000,0.000,4.50,1.80\n"
        for f in range(1, 46)
    )
    + "2,1,100,bus,0.000,5.000,0.000,0.000,0.000,12.00,2.50\n"
)
BAD = (
    "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy\n"
    "1,1,100,pedestrian/bicycle,0,0,0,0\n"
    "1,2,200,pedestrian/bicycle,0,nan,0,0\n"
)

# A prediction-challenge vehicle file with `P`-prefixed pedestrian tracks whose
# psi_rad, length and width are empty: read and reported like any other file.
CHALLENGE_WITH_PEDESTRIANS = (
    "case_id,track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
    + "".join(
        f"1,1,{f},{100 * f},car,{1.0 * f:.3f},0.000,10.000,0.000,0.000,4.50,1.80\n"
        for f in range(1, 41)
    )
    + "".join(
        f"1,P1,{f},{100 * f},pedestrian/bicycle,5.000,{0.1 * f:.3f},0.000,1.000,,,\n"
        for f in range(1, 41)
    )
    + "2,P1,1,100,pedestrian/bicycle,0.000,0.000,0.000,0.000,,,\n"
)


@pytest.fixture(autouse=True)
def only_data_commands(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests are about `data`; other subcommands' modules need not be importable."""
    monkeypatch.setattr(service.cli, "COMMAND_MODULES", ("service.commands.data",))


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "good.csv").write_text(GOOD)
    (tmp_path / "bad.csv").write_text(BAD)
    return {"good": tmp_path / "good.csv", "bad": tmp_path / "bad.csv"}


def test_inspect_prints_one_json_object_per_line(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "inspect", str(files["good"])]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1
    info = json.loads(out[0])
    assert list(info)[:3] == ["file", "format", "cases"]
    assert info["file"] == str(files["good"])
    assert (info["format"], info["tracks"], info["frames"], info["samples"]) == (
        "vehicle",
        2,
        45,
        2,
    )
    assert info["agent_types"] == {"car": 1, "other": 1}
    assert info["duration_s"] == 4.4
    assert info["errors"] == [] and len(info["warnings"]) == 1 and "'bus'" in info["warnings"][0]


def test_inspect_reports_prefixed_boxless_tracks_normally(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "challenge.csv"
    path.write_text(CHALLENGE_WITH_PEDESTRIANS)
    assert main(["data", "inspect", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["errors"] == [] and info["warnings"] == []
    assert (info["format"], info["cases"], info["tracks"], info["rows"]) == (
        "challenge_vehicle",
        2,
        3,
        81,
    )
    assert info["agent_types"] == {"car": 1, "pedestrian/bicycle": 2}
    assert (info["frames"], info["duration_s"], info["samples"]) == (41, 3.9, 2)


def test_stats_reads_prefixed_boxless_tracks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "challenge.csv"
    path.write_text(CHALLENGE_WITH_PEDESTRIANS)
    assert main(["data", "stats", "--json", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tracks"] == 3 and out["quantiles"]["speed_mps"]["n"] > 0


def test_stats_sets_pedestrians_apart_from_the_vehicles_reference(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real-recording reference is vehicles': the pedestrians' quantiles
    are a table of their own, with no reference beside them."""
    path = tmp_path / "challenge.csv"
    path.write_text(CHALLENGE_WITH_PEDESTRIANS)
    assert main(["data", "stats", str(path)]) == 0
    out = capsys.readouterr().out.split("pedestrians, bicycles and others (2 tracks")
    assert len(out) == 2 and "vehicles (1 tracks)" in out[0] and "  real" in out[0]
    assert "  real" not in out[1] and "speed_mps" in out[1]
    assert main(["data", "stats", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["vehicle_tracks"], info["other_tracks"]) == (1, 2)
    assert info["other_quantiles"]["speed_mps"]["n"] > 0


def test_inspect_exits_1_when_any_file_has_errors_but_reports_all(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.csv"
    argv = ["data", "inspect", str(files["bad"]), str(files["good"]), str(missing)]
    assert main(argv) == 1
    bad, good, gone = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert bad["errors"] == [f"{files['bad']}: line 3, column 6 (y): not a finite number: 'nan'"]
    assert bad["format"] == "pedestrian" and bad["tracks"] is None
    assert good["errors"] == [] and good["tracks"] == 2
    assert gone["file"] == str(missing) and len(gone["errors"]) == 1


def test_stats_prints_measured_and_real_quantiles(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "stats", str(files["good"])]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == f"{files['good']}: 2 tracks, vehicle"
    speed = next(line for line in out.splitlines() if line.startswith("speed_mps"))
    assert [float(v) for v in speed.split()[1:]] == pytest.approx([10.0] * 5)  # 1 m per frame
    assert "  real" in out


def test_stats_json_has_null_for_empty_quantities(
    files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    one_row = tmp_path / "one.csv"
    one_row.write_text(GOOD.splitlines()[0] + "\n" + GOOD.splitlines()[1] + "\n")
    assert main(["data", "stats", "--json", str(files["good"]), str(one_row)]) == 0
    good, single = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert good["tracks"] == 2
    assert good["quantiles"]["speed_mps"]["p50"] == pytest.approx(10.0)
    assert single["quantiles"]["speed_mps"] == {
        "p5": None, "p25": None, "p50": None, "p75": None, "p95": None, "n": 0.0
    }  # fmt: skip


def test_stats_reports_bad_files_on_stderr_and_exits_1(
    files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["data", "stats", str(files["bad"]), str(files["good"])]) == 1
    captured = capsys.readouterr()
    assert f"{files['bad']}: line 3, column 6 (y)" in captured.err
    assert "warning" in captured.err and "'bus'" in captured.err
    assert captured.out.startswith(f"{files['good']}: 2 tracks")


@pytest.mark.parametrize(
    "argv",
    [["data"], ["data", "inspect"], ["data", "stats"]],
    ids=["data", "inspect", "stats"],
)
def test_help_explains_with_an_example(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert f"usage: hybrid-predict {' '.join(argv)}" in text
    assert "example" in text and f"hybrid-predict {' '.join(argv[:2])}" in text.split("example")[1]


def test_inspect_without_files_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["data", "inspect"])
    assert stop.value.code == 2
