"""replay.files: atomic writes of files and folders."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from replay.files import (
    atomic_binary_file,
    atomic_folder,
    atomic_text_file,
    atomic_write_bytes,
    atomic_write_text,
)


@pytest.fixture
def umask_027() -> Iterator[None]:
    old = os.umask(0o027)
    try:
        yield
    finally:
        os.umask(old)


def test_writes_create_the_folder_and_replace_the_file(tmp_path: Path) -> None:
    path = tmp_path / "a" / "b" / "out.txt"
    atomic_write_text(path, "first\n")
    atomic_write_text(path, (f"{i}\r\n" for i in range(3)))  # chunks, newlines as given
    assert path.read_bytes() == b"0\r\n1\r\n2\r\n"
    atomic_write_bytes(tmp_path / "out.bin", b"\x00\x01")
    assert (tmp_path / "out.bin").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.txt"]


@pytest.mark.parametrize("binary", [False, True])
def test_a_failed_block_leaves_the_old_file_and_no_temporary(tmp_path: Path, binary: bool) -> None:
    path = tmp_path / "results.json"
    path.write_text("old\n")
    with pytest.raises(RuntimeError, match="disk on fire"):
        if binary:
            with atomic_binary_file(path) as binary_handle:
                binary_handle.write(b"half")
                raise RuntimeError("disk on fire")
        else:
            with atomic_text_file(path) as text_handle:
                text_handle.write("half")
                raise RuntimeError("disk on fire")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_permissions_follow_the_umask(tmp_path: Path, umask_027: None) -> None:
    atomic_write_text(tmp_path / "t.txt", "x")
    atomic_write_bytes(tmp_path / "b.bin", b"x")
    for name in ("t.txt", "b.bin"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o640, name


def test_atomic_folder_replaces_a_folder_and_cleans_up_on_error(tmp_path: Path) -> None:
    target = tmp_path / "models"
    target.mkdir()
    (target / "stale.pt").write_bytes(b"stale")

    with atomic_folder(target) as folder:
        assert folder.parent == tmp_path and folder != target
        assert not (target / "new.pt").exists()  # nothing shows before the block ends
        (folder / "new.pt").write_bytes(b"new")
    assert sorted(p.name for p in target.iterdir()) == ["new.pt"]
    assert [p.name for p in tmp_path.iterdir()] == ["models"]

    with pytest.raises(RuntimeError, match="training diverged"):
        with atomic_folder(target) as folder:
            (folder / "broken.pt").write_bytes(b"half")
            raise RuntimeError("training diverged")
    assert sorted(p.name for p in target.iterdir()) == ["new.pt"]
    assert (target / "new.pt").read_bytes() == b"new"
    assert [p.name for p in tmp_path.iterdir()] == ["models"]

    fresh = tmp_path / "deeper" / "fresh"
    with atomic_folder(fresh) as folder:
        (folder / "a.txt").write_text("a")
    assert (fresh / "a.txt").read_text() == "a"


def test_an_output_lock_is_exclusive_and_dies_with_its_process(tmp_path: Path) -> None:
    """A second claim on a held output names it and its owner; a release or
    the owner's death (SIGKILL) frees it, and no lock file is left behind."""
    import signal
    import subprocess
    import sys

    from replay.files import OutputBusy, OutputLock

    out = tmp_path / "decisions.msgpack"
    held = OutputLock(out)
    busy = rf"decisions.msgpack is being written .*pid {os.getpid()}"
    with pytest.raises(OutputBusy, match=busy):
        OutputLock(out)
    held.release()
    held.release()  # idempotent
    assert [p.name for p in tmp_path.iterdir()] == []
    OutputLock(out).release()
    owner = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from replay.files import OutputLock; "
         f"OutputLock({str(out)!r}); print('held', flush=True); time.sleep(60)"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert owner.stdout is not None and owner.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusy, match=f"pid {owner.pid}"):
            OutputLock(out)
    finally:
        owner.send_signal(signal.SIGKILL)
        owner.wait()
    OutputLock(out).release()
