"""State-action features ``phi(s, a)``, scaled so ``||phi(s, a)||_2 <= 1``, and the baselines' hand-made bases.

The paper's max-margin analysis needs ``||phi|| <= 1`` (and ``||w|| <= 1``). We scale by a
constant rather than normalising each sample, so the reward ``w . phi(s, a)`` stays linear in the
underlying state features: with ``||phi(s)|| <= B`` the constant ``1 / sqrt(B^2 + 1)`` suffices.
"""

from sb3_batchirl.features.base import (
    LAYOUTS,
    STATE_FEATURES,
    ProductStateActionFeatures,
    SavedStateFeatures,
    StateActionFeatures,
    feature_map_from_config,
    register_state_features,
)
from sb3_batchirl.features.handmade import (
    HANDMADE_BASES,
    RFF_GAMMAS,
    GaussianKernelStateFeatures,
    HandmadeBasis,
    RandomFourierStateFeatures,
    gaussian_grid_basis,
    handmade_feature_map,
    random_fourier_basis,
    register_handmade_basis,
)
from sb3_batchirl.features.quadratic import MAX_QUADRATIC_OBS_DIM, QuadraticStateFeatures, quadratic_feature_map

__all__ = [
    "HANDMADE_BASES",
    "LAYOUTS",
    "MAX_QUADRATIC_OBS_DIM",
    "RFF_GAMMAS",
    "STATE_FEATURES",
    "GaussianKernelStateFeatures",
    "HandmadeBasis",
    "ProductStateActionFeatures",
    "QuadraticStateFeatures",
    "RandomFourierStateFeatures",
    "SavedStateFeatures",
    "StateActionFeatures",
    "feature_map_from_config",
    "gaussian_grid_basis",
    "handmade_feature_map",
    "quadratic_feature_map",
    "random_fourier_basis",
    "register_handmade_basis",
    "register_state_features",
]
