"""Dynamics models fitted on the demonstrations: next-state ensembles with a disagreement score."""

from sb3_batchirl.dynamics.ensemble import DynamicsEnsemble, DynamicsModel, TabularEnsemble, fit_dynamics

__all__ = ["DynamicsEnsemble", "DynamicsModel", "TabularEnsemble", "fit_dynamics"]
