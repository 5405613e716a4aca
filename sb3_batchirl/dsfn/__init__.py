"""Deep Successor Feature Networks: off-policy feature expectations of any policy from expert-only data."""

from sb3_batchirl.dsfn.dsfn import DSFN, MODES, DSFNResult
from sb3_batchirl.dsfn.intervals import LowSupportWarning
from sb3_batchirl.dsfn.model_continuation import WALK_DYNAMICS
from sb3_batchirl.dsfn.policies import SuccessorFeatureNetwork

__all__ = ["DSFN", "MODES", "WALK_DYNAMICS", "DSFNResult", "LowSupportWarning", "SuccessorFeatureNetwork"]
