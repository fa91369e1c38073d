"""The paper's figures as PNG files: the predictor scatter (e2e ADE against plan
ADE, per sample, validation and test) and, per detector, the same scatter
coloured by its decision. Each file is written atomically (replay.files), so
a file that exists is complete."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from predictors.prediction import ade_m
from replay.files import atomic_binary_file

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from detectors.evaluation import SplitOutcome
    from service.offline.experiment_detectors import DetectorResults

GRAY, ORANGE, BLUE = "#8c8c8c", "#f28e2b", "#4e79a7"


def save_png(fig: Figure, path: Path) -> None:
    """Write `fig` as a PNG (110 dpi) to `path` atomically (replay.files; the
    folder made if missing): a file that exists is complete."""
    with atomic_binary_file(path) as handle:
        fig.savefig(handle, format="png", dpi=110)


def _scatter(
    ax: Axes, split: SplitOutcome, colour_by: np.ndarray, title: str, labels: tuple[str, str]
) -> None:
    e2e = ade_m(split.e2e_xy_m, split.truth_xy_m)
    plan = ade_m(split.plan_xy_m, split.truth_xy_m)
    top = float(np.quantile(np.r_[e2e, plan], 0.995)) * 1.05
    for flag, colour, label in ((False, GRAY, labels[0]), (True, ORANGE, labels[1])):
        rows = colour_by == flag
        ax.scatter(e2e[rows], plan[rows], s=4, c=colour, alpha=0.6, label=f"{label} ({rows.sum()})")
    ax.plot([0, top], [0, top], color=BLUE, lw=1, label="equal ADE")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("e2e ADE (m)")
    ax.set_ylabel("plan ADE (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7, markerscale=2)


def write_figures(out_dir: Path, results: DetectorResults) -> list[str]:
    """Write predictors.png and detector_<name>.png; return the file names."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    names = []
    panels: list[tuple[str, dict[str, np.ndarray], tuple[str, str]]] = [
        (
            "predictors",
            {k: s.switch for k, s in results.splits.items()},
            ("good", "switch case (e2e ADE > threshold)"),
        )
    ]
    for method, per_split in results.decisions.items():
        panels.append(
            (
                f"detector_{method.replace('+', '_')}",
                {k: d.fired for k, d in per_split.items()},
                ("kept e2e", "switched to plan"),
            )
        )
    for name, colour_by, labels in panels:
        fig, axes = plt.subplots(1, len(results.splits), figsize=(10, 4.6))
        for ax, (split, outcome) in zip(np.atleast_1d(axes), results.splits.items()):
            _scatter(
                ax, outcome, colour_by[split], f"{name.removeprefix('detector_')}: {split}", labels
            )
        fig.tight_layout()
        save_png(fig, out_dir / f"{name}.png")
        plt.close(fig)
        names.append(f"{name}.png")
    return names
