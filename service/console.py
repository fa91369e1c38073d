"""The one progress and status reporter of the command-line tools: status lines
with the elapsed time, and progress bars with an ETA (tqdm), on one text stream.

    console = Console(sys.stderr, "models")
    console.say("training the social LSTM")      # models: training the social LSTM (3.2 s)
    for run in console.each(runs, "generating", "run"): ...
    with console.bar(7, "experiment 1", "stage") as stages: ... stages.update(note="lstm")
    train_lstm(..., progress=console.training())  # predictors' TrainingProgress

On a terminal the bars are redrawn in place (tqdm, at most every REDRAW_S) and
status lines print above them. On any other stream (a CI log, a file) nothing
is redrawn: one line per update (an epoch, a generated run, a stage), so logs
stay readable. With no stream (None) everything is silent.

Layering: predictors and detectors never import this module. They report
through the small interfaces they define, which a Console implements:
predictors.lstm.training.TrainingProgress (`training()`) and the detectors'
line sink, detectors.features.ProgressLines (`line`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from types import TracebackType
from typing import TYPE_CHECKING, Final, TextIO, TypeVar

from tqdm import tqdm

if TYPE_CHECKING:
    from predictors.lstm.training import EpochMetrics, TrainingProgress

T = TypeVar("T")
REDRAW_S: Final = 0.1  # tqdm's mininterval: a terminal bar redraws at most this often


def _is_terminal(stream: TextIO | None) -> bool:
    try:
        return stream is not None and stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


class Console:
    """Status lines and progress bars on `stream` (module docstring); `prefix`
    starts every status line ("models: ..."). The elapsed time of a status
    line counts from the Console's creation."""

    def __init__(self, stream: TextIO | None, prefix: str = "") -> None:
        self.stream = stream
        self.prefix = prefix
        self.terminal = _is_terminal(stream)
        self.started = time.perf_counter()

    @classmethod
    def of(cls, log: Console | TextIO | None, prefix: str = "") -> Console:
        """`log` itself if it is a Console, else a Console on that stream."""
        return log if isinstance(log, Console) else cls(log, prefix)

    @property
    def silent(self) -> bool:
        return self.stream is None

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.started

    def say(self, text: str) -> None:
        """A status line: the prefix, the text, the seconds since the start."""
        head = f"{self.prefix}: " if self.prefix else ""
        self.line(f"{head}{text} ({self.elapsed_s():.1f} s)")

    def line(self, text: str) -> None:
        """A line as it is (above any bar on a terminal)."""
        if self.stream is None:
            return
        if self.terminal:
            tqdm.write(text, file=self.stream)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

    def bar(self, total: int | None, desc: str, unit: str = "it") -> Bar:
        """A progress bar with ETA over `total` steps (a context manager)."""
        return Bar(self, total, desc, unit)

    def each(
        self,
        items: Sequence[T],
        desc: str,
        unit: str = "it",
        name: Callable[[T], str] = str,
    ) -> Iterator[T]:
        """`items`, one by one, with a bar; the bar names the item done last."""
        with self.bar(len(items), desc, unit) as bar:
            for item in items:
                yield item
                bar.update(note=name(item))

    def training(self) -> TrainingProgress | None:
        """A TrainingProgress for predictors.lstm.training (None when silent):
        on a terminal a bar over the batches up to max_epochs (so its ETA is an
        upper bound: early stopping may end sooner); one line per epoch always,
        with the time so far and at most left."""
        return None if self.silent else _TrainingBar(self)


class Bar:
    """A progress bar: tqdm on a terminal; one line per `update` (tqdm's meter
    text: share, count, elapsed<remaining, rate, note) on another stream."""

    def __init__(self, console: Console, total: int | None, desc: str, unit: str) -> None:
        self.console, self.total, self.desc, self.unit = console, total, desc, unit
        self.n = 0
        self.started = time.perf_counter()
        self._tqdm = tqdm(
            total=total,
            desc=desc,
            unit=unit,
            file=console.stream,
            disable=not console.terminal,
            mininterval=REDRAW_S,
            dynamic_ncols=True,
        )

    def update(self, n: int = 1, note: str | None = None) -> None:
        self.n += n
        if self.console.terminal:
            if note is not None:
                self._tqdm.set_postfix_str(note, refresh=False)
            self._tqdm.update(n)
        elif not self.console.silent:
            elapsed = time.perf_counter() - self.started
            self.console.line(
                tqdm.format_meter(
                    self.n,
                    self.total,
                    elapsed,
                    ncols=0,
                    prefix=self.desc,
                    unit=self.unit,
                    postfix=note,
                )
            )

    def close(self) -> None:
        self._tqdm.close()

    def __enter__(self) -> Bar:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


class _TrainingBar:
    """Console.training(): implements predictors.lstm.training.TrainingProgress."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self.label, self.max_epochs = "", 0
        self.started = time.perf_counter()
        self._tqdm: tqdm | None = None

    def start(self, label: str, max_epochs: int, batches_per_epoch: int) -> None:
        self.label, self.max_epochs = label, max_epochs
        self.started = time.perf_counter()
        if self.console.terminal:
            self._tqdm = tqdm(
                total=max_epochs * batches_per_epoch,
                desc=self._desc(0),
                unit="batch",
                file=self.console.stream,
                leave=False,
                mininterval=REDRAW_S,
                dynamic_ncols=True,
            )

    def _desc(self, epoch: int) -> str:
        return f"{self.label} epoch {epoch + 1}/{self.max_epochs}"

    def batch(self, epoch: int, done: int, total: int, mean_loss: float) -> None:
        if self._tqdm is not None:
            self._tqdm.set_postfix_str(f"nll {mean_loss:.2f}", refresh=False)
            self._tqdm.update(1)

    def epoch(self, metrics: EpochMetrics, best: bool) -> None:
        m, done = metrics, metrics.epoch + 1
        elapsed = time.perf_counter() - self.started
        left = elapsed / done * (self.max_epochs - done)
        if self._tqdm is not None:  # before the line, which redraws the bar
            self._tqdm.set_description_str(self._desc(done), refresh=False)
        self.console.line(
            f"{self._desc(m.epoch)} train nll {m.train_nll:.2f} val nll {m.val_nll:.2f} "
            f"ade {m.val_ade_m:.3f} m fde {m.val_fde_m:.3f} m ({m.seconds:.1f} s)"
            f"{' *' if best else ''} "
            f"[{tqdm.format_interval(elapsed)}<{tqdm.format_interval(left)}]"
        )

    def stop(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()
            self._tqdm = None
