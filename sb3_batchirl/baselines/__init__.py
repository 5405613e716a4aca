"""The paper's baselines (Klein et al.): LSTD-mu feature expectations and SCIRL, on hand-made features."""

from sb3_batchirl.baselines.lstd_mu import DataPolicy, LSTDMu, LSTDMuError, LSTDMuResult
from sb3_batchirl.baselines.scirl import SCIRL, StateReward, monte_carlo_state_mu, structured_hinge_descent

__all__ = [
    "SCIRL",
    "DataPolicy",
    "LSTDMu",
    "LSTDMuError",
    "LSTDMuResult",
    "StateReward",
    "monte_carlo_state_mu",
    "structured_hinge_descent",
]
