"""Baselines: the paper's (Klein et al.: LSTD-mu feature expectations and SCIRL, on hand-made features), and RED
(random expert distillation, Wang et al. 2019), a reward learned from expert pairs alone."""

from sb3_batchirl.baselines.lstd_mu import DataPolicy, LSTDMu, LSTDMuError, LSTDMuResult
from sb3_batchirl.baselines.red import RED, REDReward
from sb3_batchirl.baselines.scirl import SCIRL, StateReward, monte_carlo_state_mu, structured_hinge_descent

__all__ = [
    "RED",
    "SCIRL",
    "DataPolicy",
    "LSTDMu",
    "LSTDMuError",
    "LSTDMuResult",
    "REDReward",
    "StateReward",
    "monte_carlo_state_mu",
    "structured_hinge_descent",
]
