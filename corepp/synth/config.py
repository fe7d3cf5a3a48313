"""Configuration and summary of a synthetic dataset."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from corepp.cli_config import check_ranges, cli
from corepp.errors import CoreppError
from corepp.synth.shapes import CULTIVAR_SHAPES

__all__ = ["SynthConfig", "SynthSummary", "DEFAULT_CULTIVAR_WEIGHTS", "SetupPreset", "SETUPS"]

# Roughly the real mix (82 % Sayaka) but with enough Corolle and Kitahime to matter in training and tests.
DEFAULT_CULTIVAR_WEIGHTS: dict[str, float] = {"Sayaka": 0.6, "Kitahime": 0.2, "Corolle": 0.2}


@dataclass(frozen=True)
class SetupPreset:
    """One real recording set-up: the 2023 recordings (those of the paper) or the 2025 ones (camera higher).

    Attributes:
        name: ``2023`` or ``2025``; also the year of ``measurement_day`` in ground_truth.csv, which is how an
            evaluation tells the set-ups apart.
        camera_height_mm: Inclusive range of the camera height above the belt, drawn per recording (the belt
            lies :data:`corepp.synth.scene.BELT_DEPTH_OFFSET_MM` further: 2023 ~345 mm, 2025 ~460-470 mm).
        measurement_days: Dates a recording of this set-up is stamped with (one drawn per recording).
    """

    name: str
    camera_height_mm: tuple[float, float]
    measurement_days: tuple[str, ...]


SETUPS: dict[str, SetupPreset] = {
    "2023": SetupPreset("2023", (330.0, 330.0), ("2023-09-12", "2023-09-13", "2023-09-14", "2023-09-15")),
    "2025": SetupPreset("2025", (445.0, 455.0), ("2025-09-16", "2025-09-17", "2025-09-18", "2025-09-19")),
}


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesise.

    Attributes:
        tubers: Number of marked tubers (one recording each).
        seed: Master seed; tuber ids are ``syn{seed}-{i:03d}`` so datasets with different seeds never share ids.
        cultivars: Cultivars to draw from.
        cultivar_weights: Mixing weights (same order as ``cultivars``); None = :data:`DEFAULT_CULTIVAR_WEIGHTS`
            (renormalised over the chosen cultivars). Counts are allotted by largest remainder, then shuffled.
        split: ``auto`` = deterministic 70/15/15 train/val/test; otherwise every tuber gets that split.
        frames_per_tuber: Inclusive range of frames per recording.
        setup: Recording set-up (:data:`SETUPS`): ``2023`` (camera ~330 mm above the belt), ``2025`` (belt at
            ~460-470 mm), or ``mixed`` (each recording one of the two, half each, fixed by the seed).
        camera_height_mm: Explicit camera height above the belt for every recording, overriding the set-up's
            range (the belt lies 15 mm further); None = from the set-up. ``measurement_day`` still follows
            the set-up.
        mask: ``polygon`` = an annotator-like polygon (12-40 jittered vertices along the visible
            silhouette, so it cuts into the tuber in places and bleeds onto the belt or a neighbour in others,
            as the real LabelMe masks do); ``exact`` = the ray-cast visible pixels.
        overwrite: Write into a non-empty ``out_dir`` after removing the files of the dataset there (its
            ground_truth.csv and every tuber it lists or a generator id names); without it a non-empty
            ``out_dir`` is refused.
        tare: Soil clods and stones on field-harvested (Sayaka) recordings.
        neighbours: Inclusive range of how many other tubers share the belt with the marked one.
        size_quantiles: The band of each cultivar's size distribution the marked tubers are stratified over,
            as quantiles of every size score; (0, 1) = the whole distribution, as the real tables have it.
            A narrower upper band (e.g. 0.85 1) enriches a training set in the rare large tubers, of which
            the real distribution gives a few per hundred (2025 Kitahime: 7 % over 400 ml); a test set
            keeps the default.
        workers: Processes; results do not depend on it.
        progress: Show a tqdm progress bar.
    """

    tubers: int = field(default=12, metadata=cli("marked tubers (one recording each)", min=1))
    seed: int = field(default=0, metadata=cli("master seed (tuber ids are syn<seed>-<i>)"))
    cultivars: tuple[str, ...] = field(
        default=("Sayaka", "Kitahime", "Corolle"), metadata=cli("cultivars to draw from")
    )
    cultivar_weights: tuple[float, ...] | None = field(default=None, metadata=cli(
        "mixing weights, one per cultivar (default: the real mix, renormalised over the chosen cultivars)", min=0.0))
    split: Literal["auto", "train", "val", "test"] = field(default="auto", metadata=cli(
        "auto = deterministic 70/15/15 train/val/test; otherwise every tuber gets that split"))
    frames_per_tuber: tuple[int, int] = field(default=(20, 30), metadata=cli(
        "inclusive range of frames per recording", metavar=("MIN", "MAX"), min=1))
    setup: Literal["2023", "2025", "mixed"] = field(default="2023", metadata=cli(
        "recording set-up: 2023 (camera ~330 mm above the belt), 2025 (belt at ~460-470 mm), or mixed (each "
        "recording one of the two, half each, fixed by the seed); written to ground_truth.csv as the "
        "measurement_day's year"))
    camera_height_mm: float | None = field(default=None, metadata=cli(
        "camera height above the belt for every recording, overriding the set-up's"))
    mask: Literal["polygon", "exact"] = field(default="polygon", metadata=cli(
        "polygon: annotator-like polygons that cut in and bleed out like the real LabelMe masks; exact: the "
        "visible pixels"))
    overwrite: bool = field(default=False, metadata=cli(
        "write into a non-empty OUT, first removing the dataset there (its ground_truth.csv and the files of "
        "every tuber it lists)"))
    tare: bool = field(default=True, metadata=cli("soil clods and stones on field-harvested (Sayaka) recordings"))
    neighbours: tuple[int, int] = field(default=(6, 14), metadata=cli(
        "inclusive range of other tubers on the belt", metavar=("MIN", "MAX"), min=0))
    size_quantiles: tuple[float, float] = field(default=(0.0, 1.0), metadata=cli(
        "band of each cultivar's size distribution (quantiles of every size score) the tubers are stratified "
        "over; e.g. 0.85 1 for large tubers only", metavar=("LO", "HI"), min=0.0))
    workers: int = field(default=1, metadata=cli("processes (results do not depend on it)", min=1))
    progress: bool = field(default=True, metadata=cli("progress bar", negative_flag="--quiet"))

    def __post_init__(self) -> None:
        check_ranges(self)
        if not self.cultivars:
            raise CoreppError("at least one cultivar is needed")
        unknown = [c for c in self.cultivars if c not in CULTIVAR_SHAPES]
        if unknown:
            raise CoreppError(f"unknown cultivar(s) {unknown}; known: {sorted(CULTIVAR_SHAPES)}")
        if self.cultivar_weights is not None and (
            len(self.cultivar_weights) != len(self.cultivars) or min(self.cultivar_weights) < 0
            or sum(self.cultivar_weights) <= 0
        ):
            raise CoreppError("cultivar_weights must be non-negative, one per cultivar, not all zero")
        if self.split not in ("auto", "train", "val", "test"):
            raise CoreppError(f"split must be auto|train|val|test, got {self.split!r}")
        lo, hi = self.frames_per_tuber
        if not 1 <= lo <= hi <= 200:
            raise CoreppError(f"frames_per_tuber must satisfy 1 <= lo <= hi <= 200, got {self.frames_per_tuber}")
        if self.setup not in ("2023", "2025", "mixed"):
            raise CoreppError(f"setup must be 2023|2025|mixed, got {self.setup!r}")
        if self.mask not in ("polygon", "exact"):
            raise CoreppError(f"mask must be polygon|exact, got {self.mask!r}")
        if self.camera_height_mm is not None and not 150.0 <= self.camera_height_mm <= 1000.0:
            raise CoreppError(f"camera_height_mm {self.camera_height_mm} is outside 150..1000")
        if not 0 <= self.neighbours[0] <= self.neighbours[1] <= 60:
            raise CoreppError(f"neighbours must satisfy 0 <= lo <= hi <= 60, got {self.neighbours}")
        if not 0.0 <= self.size_quantiles[0] < self.size_quantiles[1] <= 1.0:
            raise CoreppError(f"size_quantiles must satisfy 0 <= lo < hi <= 1, got {self.size_quantiles}")

    def weights(self) -> list[float]:
        if self.cultivar_weights is not None:
            w = list(self.cultivar_weights)
        else:
            w = [DEFAULT_CULTIVAR_WEIGHTS.get(c, 0.2) for c in self.cultivars]
        total = sum(w)
        return [x / total for x in w]


@dataclass(frozen=True)
class SynthSummary:
    """What :func:`corepp.synth.synthesize` wrote."""

    out_dir: str
    tuber_ids: tuple[str, ...]
    n_frames: int
    seconds: float
    frames_per_tuber: dict[str, int] = field(default_factory=dict)
