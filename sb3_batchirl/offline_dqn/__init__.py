"""Offline Double DQN (with discrete BCQ or CQL) that solves an MDP from a fixed buffer."""

from sb3_batchirl.offline_dqn.offline_dqn import OfflineDDQN
from sb3_batchirl.offline_dqn.policies import MlpPolicy, OfflineQPolicy

__all__ = ["MlpPolicy", "OfflineDDQN", "OfflineQPolicy"]
