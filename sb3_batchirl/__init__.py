"""sb3_batchirl: truly batch apprenticeship learning (TRIL + DSFN max-margin IRL) for Stable-Baselines3."""

from sb3_batchirl.data import DemonstrationBuffer, Trajectory, collect_demonstrations, load_demonstrations
from sb3_batchirl.dsfn import DSFN
from sb3_batchirl.irl.batch_irl import BatchIRL
from sb3_batchirl.offline_dqn import OfflineDDQN
from sb3_batchirl.rewards import LearnedReward, LearnedRewardVecEnvWrapper, LearnedRewardWrapper
from sb3_batchirl.tril import TRIL, TRILFeaturesExtractor
from sb3_batchirl.version import __version__

__all__ = [
    "DSFN",
    "TRIL",
    "BatchIRL",
    "DemonstrationBuffer",
    "LearnedReward",
    "LearnedRewardVecEnvWrapper",
    "LearnedRewardWrapper",
    "OfflineDDQN",
    "TRILFeaturesExtractor",
    "Trajectory",
    "__version__",
    "collect_demonstrations",
    "load_demonstrations",
]
