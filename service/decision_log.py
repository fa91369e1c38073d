"""The decision log: what the service decided and published, per frame and agent.

A file of concatenated msgpack maps (read them with `read_decision_log`):

    {"kind": "header", "v": 2, "instance", "policy", "detector", "threshold",
     "calibrated", "route_priors": [str] the route priors given (serve
     --route-prior; absent in logs written before them), "models": manifest}
    {"kind": "frame", "scene", "frame", "t_data_ms", "t_send_ns", "t_recv_ns",
     "t_pub_ns", "ids": [int], "source": [str], "score": f4 (N,) (NaN: none),
     "since_frame": [int], "mean": f4 (N, 30, 2) the published means,
     "std": f4 (N, 30, 2) their stds as published (calibrated unless the
     header's "calibrated" is false; absent in logs written before it),
     "tail": f4 (N, 30) the tails published with them (wire version 4: each
     step a Student-t; absent in logs written before them: Gaussians),
     "e2e_ids": [int], "e2e_mean": f4 (M, 30, 2) the e2e means of agents that
     were published from another source (so e2e-only numbers can be computed),
     "switches": [[agent, to_source, score, detector_steps]],
     "started_on_plan": [int] the agents the policy started on the planner
     (service.policy: the stream's record, no detector switch; absent in logs
     written before it), "stages_ms": {..},
     "plan_weight": the plan's share of the rows published from the planner
     (service.plan_blend; absent in logs written before it), "cv_weight" the
     Kalman prediction's share of them (absent before it joined the blend),
     "mode_ids": [int] the agent of each mode (the other ways an agent may
     take, wire version 5), "mode_p": f4 (M,) their probabilities,
     "mode_mean": f4 (M, 30, 2) their e2e means (absent before modes)}
    {"kind": "end", "frames": int, "counters": {..}}

Arrays are the wire's array maps (replay.stream.wire.encode_array: dtype,
shape and raw little-endian bytes), read back with `decode_array`. Version 1
logs (arrays without a dtype, 0 for "no score") are refused with their version.
The file is written as PATH.part, flushed at least every `flush_every_s`, and
renamed to PATH by `close()` after the end record: a PATH that exists is
complete; a crash leaves PATH.part, readable up to its last whole record,
and losing at most the records of the last `flush_every_s`. The next start
keeps it as PATH.crashed-<time>.part (never truncated; `kept_path` names it)
and writes a new PATH.part.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Final

import msgpack
import numpy as np

from replay.files import OutputLock
from replay.stream.wire import encode_array
from replay.types import Source

if TYPE_CHECKING:
    from replay.stream.wire import ObsFrame, PredFrame
    from service.pipeline import FrameResult

LOG_VERSION: Final = 2  # 2: arrays as the wire's array maps, NaN score where none


def frame_record(
    obs: ObsFrame, result: FrameResult, pred: PredFrame, t_pub_ns: int
) -> dict[str, Any]:
    """The frame record (module docstring) of one processed frame: `pred` is the
    message as published (its stages_ms complete), `t_pub_ns` its publish time."""
    other = np.array([src is not Source.E2E for src in pred.sources], dtype=bool)
    other &= np.isfinite(result.e2e_mean_xy_m[:, 0, 0])
    modes = pred.modes
    assert modes is not None  # PredFrame always holds its (maybe empty) modes
    return {
        "scene": obs.scene,
        "frame": obs.frame,
        "t_data_ms": obs.t_data_ms,
        "t_send_ns": obs.t_send_ns,
        "t_recv_ns": pred.t_recv_ns,
        "t_pub_ns": t_pub_ns,
        "ids": list(obs.ids),
        "source": [s.value for s in pred.sources],
        "score": encode_array(pred.score),
        "since_frame": list(pred.since_frame),
        "mean": encode_array(pred.mean_xy_m),
        "std": encode_array(pred.std_xy_m),
        "tail": encode_array(pred.tail),
        "e2e_ids": [obs.ids[i] for i in np.flatnonzero(other)],
        "e2e_mean": encode_array(result.e2e_mean_xy_m[other]),
        "switches": [
            [s.agent_id, s.to_source.value, s.score, s.detector_steps] for s in result.switches
        ],
        "started_on_plan": list(result.started_on_plan),
        "stages_ms": dict(pred.stages_ms),
        "plan_weight": result.plan_weight,
        "cv_weight": result.cv_weight,
        "mode_ids": [pred.ids[i] for i in modes.rows],
        "mode_p": encode_array(modes.p),
        "mode_mean": encode_array(modes.mean_xy_m),
    }


class DecisionLog:
    def __init__(self, path: Path, header: dict[str, Any], flush_every_s: float = 1.0) -> None:
        self.path = Path(path)
        if not self.path.parent.is_dir():
            raise ValueError(f"decision log {self.path}: folder {self.path.parent} does not exist")
        if self.path.is_dir():
            raise IsADirectoryError(f"decision log {self.path} is a folder")
        self.part_path = self.path.with_name(self.path.name + ".part")
        # held until close: a PATH.part of a live run is never taken for a crashed one
        self._lock = OutputLock(self.path)
        try:
            self.kept_path = _keep_crashed(self.part_path)
            self._file: BinaryIO | None = open(self.part_path, "xb")  # noqa: SIM115
        except BaseException:
            self._lock.release()
            raise
        self._packer = msgpack.Packer(use_bin_type=True)
        self.frames = 0
        self._flush_every_s = flush_every_s
        self._last_flush = time.monotonic()
        self._write({"kind": "header", "v": LOG_VERSION, **header})
        self._file.flush()  # a crash at any time leaves a readable log

    def _write(self, record: dict[str, Any]) -> None:
        if self._file is None:
            raise ValueError(f"decision log {self.path} is closed")
        self._file.write(self._packer.pack(record))
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Hand the buffered records to the OS if the last flush is older than
        `flush_every_s` (the service also calls it while idle, so that a record
        never waits in the buffer for the next one)."""
        if self._file is not None and time.monotonic() - self._last_flush >= self._flush_every_s:
            self._file.flush()
            self._last_flush = time.monotonic()

    def frame(self, record: dict[str, Any]) -> None:
        self._write({"kind": "frame", **record})
        self.frames += 1

    def abandon(self) -> Path:
        """Stop writing after a write failed: the file is closed as it is and
        stays PATH.part (readable up to its last whole record), never renamed
        to PATH. Returns its path."""
        if self._file is not None:
            try:
                self._file.close()
            except OSError:
                pass  # the buffered tail could not be written either
            self._file = None
        self._lock.release()
        return self.part_path

    def close(self, counters: dict[str, Any] | None = None) -> None:
        """Write the end record, flush, fsync, rename PATH.part -> PATH. Idempotent."""
        if self._file is None:
            return
        self._write({"kind": "end", "frames": self.frames, "counters": counters or {}})
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file = None
        try:
            os.replace(self.part_path, self.path)
        finally:
            self._lock.release()


def _keep_crashed(part_path: Path) -> Path | None:
    """A PATH.part left by a run that never closed (a crash, a SIGKILL) is
    renamed PATH.crashed-<its modification time>.part, never truncated: it stays
    readable up to its last whole record. Returns the new name, or None."""
    if not part_path.exists():
        return None
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(part_path.stat().st_mtime))
    stem = part_path.name[: -len(".part")]
    kept = part_path.with_name(f"{stem}.crashed-{stamp}.part")
    n = 1
    while kept.exists():
        n += 1
        kept = part_path.with_name(f"{stem}.crashed-{stamp}-{n}.part")
    os.replace(part_path, kept)
    return kept


def read_decision_log(path: Path) -> Iterator[dict[str, Any]]:
    """The records of a decision log, in order. ValueError if it is not one, or
    (for PATH, not PATH.part) if it lacks its end record."""
    path = Path(path)
    with open(path, "rb") as handle:
        unpacker = msgpack.Unpacker(handle, raw=False, max_buffer_size=64 << 20)
        first = True
        ended = False
        try:
            for record in unpacker:
                if first:
                    if not isinstance(record, dict) or record.get("kind") != "header":
                        raise ValueError(f"{path}: not a decision log (no header record)")
                    if record.get("v") != LOG_VERSION:
                        raise ValueError(f"{path}: decision log version {record.get('v')!r}")
                    first = False
                ended = isinstance(record, dict) and record.get("kind") == "end"
                yield record
        except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith(str(path)):
                raise
            raise ValueError(f"{path}: corrupt decision log record: {exc}") from exc
    if first:
        raise ValueError(f"{path}: empty decision log")
    if not ended and not path.name.endswith(".part"):
        raise ValueError(f"{path}: decision log has no end record (incomplete)")
