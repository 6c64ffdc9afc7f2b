"""The synthetic UAV town: the embedded default input and the ground truth of every test.

``synthesize(preset("tiny", seed=3), "out/")`` writes images, cameras, orthophoto, DSM,
tree mask, airborne and terrestrial lidar and the ground truth (see :mod:`.generate`).
"""

from gsrecon.synth.config import PRESETS, ROOF_TYPES, SynthConfig, preset
from gsrecon.synth.generate import SynthResult, synthesize

__all__ = ["PRESETS", "ROOF_TYPES", "SynthConfig", "SynthResult", "preset", "synthesize"]
