"""The decision log's files: complete under the final name, a crashed run's
PATH.part kept (never truncated) by the next start."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from service.decision_log import DecisionLog, read_decision_log

WRITER = """
import sys, time
from pathlib import Path
from service.decision_log import DecisionLog
log = DecisionLog(Path(sys.argv[1]), {"instance": "crash"}, flush_every_s=0.05)
for frame in range(1000):
    log.frame({"frame": frame})
    time.sleep(0.002)
time.sleep(0.06)
log.flush_if_due()  # what the service's worker does while idle
print("written", flush=True)
time.sleep(60)
"""


def _frames(path: Path) -> list[int]:
    return [r["frame"] for r in read_decision_log(path) if r["kind"] == "frame"]


def test_a_closed_log_is_complete_under_its_final_name(tmp_path: Path) -> None:
    path = tmp_path / "d.msgpack"
    log = DecisionLog(path, {"instance": "t"})
    for frame in range(3):
        log.frame({"frame": frame})
    log.close({"frames_predicted": 3})
    assert _frames(path) == [0, 1, 2] and not list(tmp_path.glob("*.part"))


def test_a_sigkilled_run_keeps_its_records_and_the_next_start_keeps_its_file(
    tmp_path: Path,
) -> None:
    path = tmp_path / "d.msgpack"
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert writer.stdout is not None and writer.stdout.readline().strip() == "written"
        os.kill(writer.pid, signal.SIGKILL)
    finally:
        writer.wait(10)
    part = tmp_path / "d.msgpack.part"
    assert not path.exists() and _frames(part) == list(range(1000))
    restarted = DecisionLog(path, {"instance": "restarted"})
    assert restarted.kept_path is not None and restarted.kept_path.name.endswith(".part")
    assert _frames(restarted.kept_path) == list(range(1000))  # moved, not truncated
    restarted.frame({"frame": 0})
    restarted.close()
    assert _frames(path) == [0]
    # A second crash of the same minute gets a name of its own.
    part.write_bytes(restarted.kept_path.read_bytes())
    os.utime(part, (restarted.kept_path.stat().st_mtime,) * 2)
    again = DecisionLog(path, {"instance": "again"})
    assert again.kept_path not in (None, restarted.kept_path)
    again.close()


def test_a_log_another_live_run_writes_is_refused_and_left_alone(tmp_path: Path) -> None:
    """A second writer of the same path (a serve started while the last still
    runs) is refused before it touches anything: the first's PATH.part is not
    taken for a crashed run's, and its log ends complete under its name."""
    import pytest

    from replay.files import OutputBusy

    path = tmp_path / "d.msgpack"
    first = DecisionLog(path, {"instance": "first"})
    first.frame({"frame": 0})
    with pytest.raises(OutputBusy, match="being written by another running process"):
        DecisionLog(path, {"instance": "second"})
    assert sorted(p.name for p in tmp_path.glob("*.part")) == ["d.msgpack.part"]
    first.frame({"frame": 1})
    first.close()
    assert _frames(path) == [0, 1] and not list(tmp_path.glob("*crashed*"))
    DecisionLog(path, {"instance": "third"}).close()  # free again once closed
    with pytest.raises(IsADirectoryError, match="is a folder"):
        DecisionLog(tmp_path, {"instance": "folder"})
