"""Environments: ICU-Sepsis demonstrations with exact tabular evaluation, changed-dynamics variants, and
fixed-horizon versions of the classic-control tasks and of the variants."""

from sb3_batchirl.envs.fixed_horizon import (
    FIXED_HORIZON,
    FIXED_HORIZON_OF,
    TASK_OF,
    FixedHorizonWrapper,
    make_fixed_horizon,
    register_fixed_horizon,
)
from sb3_batchirl.envs.sepsis import (
    DEATH,
    LEAKY_FEATURES,
    SEPSIS_FEATURES,
    SURVIVAL,
    SepsisModel,
    SepsisRollouts,
    clinician_action_matching_ceiling,
    empirical_action_matching_ceiling,
    generate_sepsis_demonstrations,
    load_sepsis_model,
    sample_sepsis_rollouts,
    sepsis_feature_names,
    sepsis_observations,
    sepsis_states,
    survival_rate,
)
from sb3_batchirl.envs.variants import VARIANTS, register_variants

register_variants()
register_fixed_horizon()  # after the variants: their fixed-horizon versions take the variants' time limits

__all__ = [
    "DEATH",
    "FIXED_HORIZON",
    "FIXED_HORIZON_OF",
    "LEAKY_FEATURES",
    "SEPSIS_FEATURES",
    "SURVIVAL",
    "TASK_OF",
    "VARIANTS",
    "FixedHorizonWrapper",
    "SepsisModel",
    "SepsisRollouts",
    "clinician_action_matching_ceiling",
    "empirical_action_matching_ceiling",
    "generate_sepsis_demonstrations",
    "load_sepsis_model",
    "make_fixed_horizon",
    "register_fixed_horizon",
    "register_variants",
    "sample_sepsis_rollouts",
    "sepsis_feature_names",
    "sepsis_observations",
    "sepsis_states",
    "survival_rate",
]
