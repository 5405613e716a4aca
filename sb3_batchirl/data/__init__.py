"""Demonstration data: the buffer, its constructors, files, collection and the bundled sets."""

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.bundled import BUNDLED_ENVS, load_demonstrations
from sb3_batchirl.data.collect import collect_demonstrations, random_return
from sb3_batchirl.data.converters import from_imitation, from_minari
from sb3_batchirl.data.io import DemonstrationFileError
from sb3_batchirl.data.trajectory import Trajectory

__all__ = [
    "BUNDLED_ENVS",
    "DemonstrationBuffer",
    "DemonstrationFileError",
    "Trajectory",
    "collect_demonstrations",
    "from_imitation",
    "from_minari",
    "load_demonstrations",
    "random_return",
]
