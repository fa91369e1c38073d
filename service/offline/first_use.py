"""The service's models on first use (`ensure_models`): a models folder that
exists is loaded; an absent one gets the default models shipped with the
package where they are what training would make, and is trained otherwise.
`demo` and `serve` on a fresh set-up thus start without training.

`service/default_models/` is a models folder (service.models) written by
`train_models` with the QUICK recipe on every map of the `quick` data, plus
`shipped.json`: {"data": the fingerprint of that data
(replay.synth.dataset.preset_fingerprint: the preset's scenarios and the
generator's code), "command": how it was made}. `ensure_models` copies it into
an absent models folder when what it asks for is what the folder was made
with: the same recipe, the same training data, data of the same fingerprint.
Anything else (another recipe, some maps only, a changed generator) is trained
as before. Training the folder takes 174 s on two AMD EPYC cores, the stream
fit of the detectors' thresholds included (and gives the shipped LSTM weights
and thresholds again bit for bit there, the calibration's scales within
1e-10): the part of a fresh set-up this saves.

Refresh it after changing the generator, the recipe or the training code
(tests/test_first_use.py fails while the recipe or the data fingerprint
disagree):

    python -m service.offline.first_use [DIR]   # DIR: the package's folder unless given
"""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Final, TextIO

from replay.files import atomic_folder
from replay.synth.dataset import preset_fingerprint
from service.console import Console
from service.models import LstmEngine, ServiceModels, load_models
from service.offline.training import QUICK, TrainingData, TrainingRecipe, made_from, train_models

EVERY_MAP: Final = TrainingData()
SHIPPED_MODELS_DIR: Final = Path(__file__).resolve().parent.parent / "default_models"
SHIPPED_FILE: Final = "shipped.json"
REFRESH_COMMAND: Final = "python -m service.offline.first_use"


def recipe_json(recipe: TrainingRecipe) -> object:
    """The recipe as a manifest records it (JSON types: lists, not tuples)."""
    return json.loads(json.dumps(asdict(recipe)))


def mismatch(
    folder: Path, recipe: TrainingRecipe = QUICK, data: TrainingData = EVERY_MAP
) -> str | None:
    """Why the shipped folder is not what training `recipe` on `data` would make
    (None: it is)."""
    try:
        manifest = json.loads((folder / "manifest.json").read_text())
        shipped = json.loads((folder / SHIPPED_FILE).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return f"{folder}: no readable manifest.json and {SHIPPED_FILE} ({exc})"
    if manifest.get("recipe") != recipe_json(recipe):
        return f"{folder}: trained by another recipe than {recipe.preset}'s current one"
    if made_from(manifest) != data:
        return f"{folder}: trained on {made_from(manifest)}, not on {data}"
    wanted = preset_fingerprint(recipe.preset)
    if shipped.get("data") != wanted:
        return (
            f"{folder}: trained on the {recipe.preset} data of fingerprint "
            f"{shipped.get('data')!r}, the generator now makes {wanted!r}"
        )
    return None


def copy_shipped(
    models_dir: Path,
    recipe: TrainingRecipe,
    data: TrainingData,
    console: Console,
    shipped: Path = SHIPPED_MODELS_DIR,
) -> bool:
    """Copy the shipped models into the absent `models_dir` (atomically) if they
    are what training `recipe` on `data` would make; whether it did."""
    if mismatch(shipped, recipe, data) is not None:  # also: no such folder
        return False
    with atomic_folder(models_dir) as tmp:
        for path in sorted(shipped.iterdir()):
            if path.is_file():
                shutil.copy2(path, tmp / path.name)
    console.say(
        f"{models_dir} does not exist; copied the default models shipped with the package "
        f"({shipped}: trained by the same recipe on the same generated data; "
        f"`{REFRESH_COMMAND} DIR` trains them anew)"
    )
    return True


def ensure_models(
    models_dir: Path,
    work_dir: Path,
    recipe: TrainingRecipe = QUICK,
    log: Console | TextIO | None = sys.stderr,
    lstm: LstmEngine | str = LstmEngine.TORCH,
    data: TrainingData | None = None,
) -> ServiceModels:
    """Load the folder's models, training them first when the folder is absent
    (on `data`, by default every map; the shipped copy where it is what that
    training would make: module docstring), the LSTM behind the `lstm` engine
    (serve asks for its --lstm-engine). A folder that exists but is broken is an
    error, never silently replaced; so is one made from other data than a
    `data` given."""
    if not models_dir.exists():
        console, wanted = Console.of(log, "models"), data or EVERY_MAP
        if copy_shipped(models_dir, recipe, wanted, console):
            return load_models(models_dir, lstm)
        console.say(f"{models_dir} does not exist; training the models on {wanted}")
        return train_models(models_dir, work_dir, recipe, console, wanted).with_lstm_engine(lstm)
    models = load_models(models_dir, lstm)
    if data is not None and made_from(models.manifest) != data:
        raise ValueError(
            f"{models_dir} holds models trained on {made_from(models.manifest)}, "
            f"not on {data}; give another folder or remove it"
        )
    return models


def ship(out: Path = SHIPPED_MODELS_DIR, work_dir: Path = Path("runs")) -> None:
    """Train the default models and write them, with their shipped.json, to `out`."""
    console = Console.of(sys.stderr, "first-use")
    with atomic_folder(out) as tmp:
        train_models(tmp / "models", work_dir, QUICK, console)
        for path in (tmp / "models").iterdir():
            path.rename(tmp / path.name)
        (tmp / "models").rmdir()
        doc = {"data": preset_fingerprint(QUICK.preset), "command": REFRESH_COMMAND}
        (tmp / SHIPPED_FILE).write_text(json.dumps(doc, indent=1) + "\n")
    console.say(f"wrote {out}")


if __name__ == "__main__":
    ship(Path(sys.argv[1]) if len(sys.argv) > 1 else SHIPPED_MODELS_DIR)
