"""TRIL (Transition-Regularized Imitation Learning): the warm-start policy and the feature map of batch IRL."""

from sb3_batchirl.tril.policies import (
    ObservationNormalizer,
    StateEncoder,
    TRILFeaturesExtractor,
    TRILNetwork,
    TRILPolicy,
)
from sb3_batchirl.tril.tril import TRIL

__all__ = [
    "TRIL",
    "ObservationNormalizer",
    "StateEncoder",
    "TRILFeaturesExtractor",
    "TRILNetwork",
    "TRILPolicy",
]
