"""The cloud's own ASPRS classes (2 ground, 3–5 vegetation, 6 building, 7 low noise), used where they are
plausible: :func:`class_use` for the building stage (class-6 points exist and stand above the ground),
:func:`ground_class_use` for the ground stage (class-2 points are a real share of the cloud). Each mode is
``auto`` (when plausible), ``use`` (required: an error otherwise) or ``ignore``; the answer says why.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from gsrecon.core.errors import ConfigError, InputDataError

GROUND_CLASSES, VEGETATION_CLASSES, BUILDING_CLASSES, LOW_NOISE_CLASSES = (2,), (3, 4, 5), (6,), (7,)
MODES = ("auto", "use", "ignore")


@dataclasses.dataclass(frozen=True)
class ClassUse:
    """What the cloud's classes are used for: ``mode`` as asked, ``used`` whether they are, and why."""
    mode: str
    used: bool
    reason: str
    counts: dict

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def check_mode(mode: str, key: str) -> None:
    """A config's ``classes`` key is one of :data:`MODES`."""
    if mode not in MODES:
        raise ConfigError(f"{key} {mode!r}: choose auto, use or ignore")


def _no_classes(classes, mode: str, key: str) -> ClassUse | None:
    """The answer for a cloud without a classification field (None when it has one)."""
    check_mode(mode, key)
    if classes is not None:
        return None
    if mode == "use":
        raise InputDataError("the cloud has no classification field; --classes use needs one")
    return ClassUse(mode, False, "the cloud has no classes", {})


def _verdict(mode: str, why: str | None, counts: dict, used: str) -> ClassUse:
    """``ignore``: not used; else used unless ``why`` (what makes the classes implausible), which is an
    error in ``use`` mode."""
    if mode == "ignore":
        return ClassUse(mode, False, "--classes ignore", counts)
    if why is None:
        return ClassUse(mode, True, used, counts)
    if mode == "use":
        raise InputDataError(f"--classes use, but the cloud has {why}")
    return ClassUse(mode, False, why, counts)


def class_use(classes: np.ndarray | None, height: np.ndarray, mode: Literal["auto", "use", "ignore"],
              min_height_m: float, min_points: int = 50) -> ClassUse:
    """Whether the building stage uses the cloud's ASPRS classes. ``use`` requires them (an error when
    there are no plausible building points), ``ignore`` never uses them, ``auto`` uses them when they are
    plausible: at least ``min_points`` class-6 points, most of them ``min_height_m`` above the ground."""
    none = _no_classes(classes, mode, "buildings.classes")
    if none is not None:
        return none
    c = np.asarray(classes)
    b = np.isin(c, BUILDING_CLASSES)
    counts = {"ground": int(np.isin(c, GROUND_CLASSES).sum()), "vegetation": int(np.isin(c, VEGETATION_CLASSES).sum()),
              "building": int(b.sum())}
    why = None
    if counts["building"] < min_points:
        why = f"{counts['building']} building (class 6) points, fewer than {min_points}"
    elif (above := float((height[b] >= min_height_m).mean())) < 0.5:
        why = (f"only {above:.0%} of its building (class 6) points {min_height_m} m above the ground: the classes "
               f"do not look like ASPRS building classes")
    return _verdict(mode, why, counts, "ASPRS classes 6 (building) and 3-5 (vegetation) used")


def ground_class_use(classes: np.ndarray | None, mode: Literal["auto", "use", "ignore"],
                     min_share: float = 0.01, min_points: int = 100) -> ClassUse:
    """Whether the ground stage takes the cloud's class 2 as its ground: in ``auto`` when at least
    ``min_points`` and ``min_share`` of the points are class 2 (a cloud classified by its provider);
    ``use`` requires it."""
    none = _no_classes(classes, mode, "ground.classes")
    if none is not None:
        return none
    c = np.asarray(classes)
    n = int(np.isin(c, GROUND_CLASSES).sum())
    counts = {"ground": n, "low_noise": int(np.isin(c, LOW_NOISE_CLASSES).sum()), "points": len(c)}
    need = max(min_points, int(min_share * len(c)))
    why = f"{n} ground (class 2) points, fewer than {need}" if n < need else None
    return _verdict(mode, why, counts, "ASPRS class 2 (ground) and 7 (low noise) used")


def canopy_class_use(classes: np.ndarray | None, mode: Literal["auto", "use", "ignore"],
                     min_points: int = 50) -> ClassUse:
    """Whether canopy labels come from the cloud's classes: the ground (class 2) is plausible as for
    :func:`ground_class_use`, and at least ``min_points`` points are vegetation (classes 3–5)."""
    none = _no_classes(classes, mode, "canopy.classes")
    if none is not None:
        return none
    c = np.asarray(classes)
    ground = ground_class_use(c, "auto")
    counts = {**ground.counts, "vegetation": int(np.isin(c, VEGETATION_CLASSES).sum())}
    why = None if ground.used else ground.reason
    if why is None and counts["vegetation"] < min_points:
        why = f"{counts['vegetation']} vegetation (class 3-5) points, fewer than {min_points}"
    return _verdict(mode, why, counts, "ASPRS classes 2 (ground) and 3-5 (vegetation) used")
