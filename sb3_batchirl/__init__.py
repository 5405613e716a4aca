"""sb3_batchirl: truly batch apprenticeship learning (TRIL + DSFN max-margin IRL) for Stable-Baselines3."""

from sb3_batchirl.data import DemonstrationBuffer, Trajectory, collect_demonstrations, load_demonstrations
from sb3_batchirl.version import __version__

__all__ = [
    "DemonstrationBuffer",
    "Trajectory",
    "__version__",
    "collect_demonstrations",
    "load_demonstrations",
]
