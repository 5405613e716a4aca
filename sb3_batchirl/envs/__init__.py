"""Environments: ICU-Sepsis demonstrations with exact tabular evaluation, and changed-dynamics variants."""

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

__all__ = [
    "DEATH",
    "LEAKY_FEATURES",
    "SEPSIS_FEATURES",
    "SURVIVAL",
    "VARIANTS",
    "SepsisModel",
    "SepsisRollouts",
    "clinician_action_matching_ceiling",
    "empirical_action_matching_ceiling",
    "generate_sepsis_demonstrations",
    "load_sepsis_model",
    "register_variants",
    "sample_sepsis_rollouts",
    "sepsis_feature_names",
    "sepsis_observations",
    "sepsis_states",
    "survival_rate",
]
