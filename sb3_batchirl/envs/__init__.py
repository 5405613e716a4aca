"""Clinical environments as demonstration sources: ICU-Sepsis rollouts and exact tabular evaluation."""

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

__all__ = [
    "DEATH",
    "LEAKY_FEATURES",
    "SEPSIS_FEATURES",
    "SURVIVAL",
    "SepsisModel",
    "SepsisRollouts",
    "clinician_action_matching_ceiling",
    "empirical_action_matching_ceiling",
    "generate_sepsis_demonstrations",
    "load_sepsis_model",
    "sample_sepsis_rollouts",
    "sepsis_feature_names",
    "sepsis_observations",
    "sepsis_states",
    "survival_rate",
]
