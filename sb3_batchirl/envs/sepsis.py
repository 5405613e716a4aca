"""ICU-Sepsis (Choudhary et al. 2024) as a source of clinician demonstrations, plus exact tabular evaluation.

The package's tabular MDP (716 states, 25 joint actions ``5 * fluid + vaso``) is read from its asset file
without importing the package (it imports the legacy ``gym``). Patients are rolled out under the
clinicians' estimated policy; a transition's observation is the state's 47 z-scored centroid features, then
the fluid bin given in this 4-hour step as a number 0..4; its action is the vasopressor bin (``Discrete(5)``),
as in the paper (fluids in the state, vasopressors as the action). Facts measured on icu-sepsis 2.0.1:

- ``tx_mat`` rows sum to 1; 713 (death) and 714 (survival) move to the looping 715, which no patient state
  reaches directly; ``d_0`` covers 712 patient states; ``r_mat`` is 1 on entering 714, else 0.
- ``expert_policy`` rows of patient states sum to 1 (713-715: 0) and put mass on actions the package calls
  inadmissible; ``tx_mat`` holds the package's default ("mean") dynamics for those, so sampling it
  reproduces the environment.
- centroid columns follow AI-Clinician's ``colbin + colnorm + collog`` order (:data:`SEPSIS_FEATURES`;
  column 31 correlates 1.0 with ``sofa_scores``); as in AI-Clinician's preprocessing, ``max_dose_vaso`` is
  the raw dose minus 0.5, ``re_admission`` lies in {0.1, 1.1} and ``input_4hourly`` is doubled.
- terminal states have all-zero centroids, so a trajectory ending in death or survival repeats its last
  observation as ``s'`` (``terminations`` stops bootstrapping, so that vector is never acted in).
"""

from __future__ import annotations

import functools
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.mimic import AI_CLINICIAN_FEATURES

SEPSIS_FEATURES: tuple[str, ...] = AI_CLINICIAN_FEATURES
"""The 47 centroid features, in the asset's column order."""
LEAKY_FEATURES: tuple[str, ...] = ("max_dose_vaso", "input_4hourly")
"""Features describing the same block's treatment; ``drop_leaky=True`` removes them."""
DEATH, SURVIVAL, ABSORBING = 713, 714, 715
N_PATIENT_STATES, N_BINS = 713, 5
_GENERATOR = "sb3_batchirl.envs.sepsis"
_INSTALL_HINT = (
    'pip install --no-deps "icu-sepsis==2.0.1"  (only its asset file is read; its own deps are the legacy gym)'
)


@dataclass(frozen=True, eq=False)  # compared by identity: its arrays have no single truth value
class SepsisModel:
    """The ICU-Sepsis tabular MDP; arrays are read-only (the cached loader shares them).

    ``tx_mat`` (716, 25, 716) ``P(s' | s, 5 * fluid + vaso)``; ``r_mat`` (716, 25, 716) 1 on entering
    survival; ``d_0`` (716,) start distribution; ``expert_policy`` (716, 25) the clinicians' joint policy;
    ``state_cluster_centers`` (716, 47) z-scored centroids (zeros for 713-715); ``sofa_scores`` (716,).
    """

    tx_mat: np.ndarray
    r_mat: np.ndarray
    d_0: np.ndarray
    expert_policy: np.ndarray
    state_cluster_centers: np.ndarray
    sofa_scores: np.ndarray
    feature_names: tuple[str, ...] = SEPSIS_FEATURES

    def clinician_fluid(self) -> np.ndarray:
        """(716, 5) the clinicians' marginal fluid distribution ``p(f | s)`` (zero rows for 713-715)."""
        return self.expert_policy.reshape(-1, N_BINS, N_BINS).sum(axis=2)

    def clinician_vaso(self) -> np.ndarray:
        """(716, 5, 5) the clinicians' vasopressor distribution ``p(v | s, f)``; uniform where ``p(f | s) = 0``."""
        joint = self.expert_policy.reshape(-1, N_BINS, N_BINS)
        total = joint.sum(axis=2, keepdims=True)
        return np.where(total > 0, joint / np.where(total > 0, total, 1.0), 1.0 / N_BINS)

    @functools.cached_property
    def samplers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Flat CDFs of ``tx_mat``, ``expert_policy`` and ``d_0`` for fast batched sampling (built once)."""
        return _offset_cdf(self.tx_mat), _offset_cdf(self.expert_policy), _offset_cdf(self.d_0[None])


def _asset_path() -> Path:
    spec = importlib.util.find_spec("icu_sepsis")
    if spec is None or spec.origin is None:
        raise ImportError(f"the ICU-Sepsis model needs the icu-sepsis package: {_INSTALL_HINT}")
    path = Path(spec.origin).parent / "envs" / "assets" / "dynamics.npz"
    if not path.is_file():
        raise ImportError(f"icu-sepsis is installed but {path} is missing; reinstall it: {_INSTALL_HINT}")
    return path


def load_sepsis_model(path: str | Path | None = None) -> SepsisModel:
    """Read the ICU-Sepsis MDP (cached: a second call returns the same object).

    :param path: a ``dynamics.npz`` to read instead of the installed package's asset
    :raises ImportError: when icu-sepsis is not installed (the message says how to install it)
    """
    return _load_cached(str(Path(path).resolve() if path is not None else _asset_path()))


@functools.lru_cache(maxsize=2)
def _load_cached(path: str) -> SepsisModel:
    with np.load(path, allow_pickle=False) as data:
        arrays: dict[str, Any] = {
            k: np.asarray(data[k], dtype=np.float64)
            for k in ("tx_mat", "r_mat", "d_0", "expert_policy", "state_cluster_centers", "sofa_scores")
        }
    for arr in arrays.values():
        arr.setflags(write=False)  # the cached model is shared between callers
    if arrays["tx_mat"].shape != (716, 25, 716) or arrays["state_cluster_centers"].shape != (716, 47):
        raise ValueError(f"{path} does not hold the 716-state, 25-action, 47-feature ICU-Sepsis model")
    return SepsisModel(**arrays)


@dataclass(frozen=True)
class SepsisRollouts:
    """The tabular side of generated demonstrations: one row per transition, patient after patient.

    ``state_ids`` / ``next_state_ids`` the states ``s`` / ``s'``; ``fluid_bins`` the clinicians' fluid in ``s``
    (part of the observation); ``vaso_bins`` their vasopressor bin (the action); ``next_fluid_bins`` the fluid
    given in ``s'`` (-1 where ``s'`` is death or survival); ``patient_ids`` and ``lengths`` per trajectory.
    """

    state_ids: np.ndarray
    fluid_bins: np.ndarray
    vaso_bins: np.ndarray
    next_state_ids: np.ndarray
    next_fluid_bins: np.ndarray
    patient_ids: np.ndarray
    lengths: np.ndarray

    @property
    def terminations(self) -> np.ndarray:
        """(N,) True where ``s'`` is death or survival."""
        return self.next_state_ids >= DEATH

    @property
    def truncations(self) -> np.ndarray:
        """(N,) True where the time limit cut a patient still in care."""
        ends = np.zeros(len(self.state_ids), dtype=bool)
        ends[np.cumsum(self.lengths) - 1] = True
        return ends & ~self.terminations

    @property
    def rewards(self) -> np.ndarray:
        """(N,) ICU-Sepsis reward: 1 on entering survival, else 0."""
        return (self.next_state_ids == SURVIVAL).astype(np.float32)

    def select(self, patient_ids: np.ndarray) -> SepsisRollouts:
        """The rows of the given patients, in that order."""
        starts = np.concatenate([[0], np.cumsum(self.lengths)[:-1]])
        pos = {int(p): k for k, p in enumerate(self.patient_ids)}
        idx = np.array([pos[int(p)] for p in patient_ids], dtype=np.int64)
        rows = np.concatenate([np.arange(starts[k], starts[k] + self.lengths[k]) for k in idx])
        per_row = ("state_ids", "fluid_bins", "vaso_bins", "next_state_ids", "next_fluid_bins")
        return SepsisRollouts(
            **{f: getattr(self, f)[rows] for f in per_row}, patient_ids=self.patient_ids[idx], lengths=self.lengths[idx]
        )


def _offset_cdf(probs: np.ndarray) -> np.ndarray:
    """Row CDFs laid end to end: row ``r`` spans ``[r, r + 1]``, so one ``searchsorted`` samples many rows."""
    cdf = np.cumsum(probs.reshape(-1, probs.shape[-1]), axis=1)
    total = cdf[:, -1:].copy()
    empty = total[:, 0] <= 0
    total[empty] = 1.0
    cdf /= total
    cdf[empty] = np.arange(1, cdf.shape[1] + 1) / cdf.shape[1]  # zero rows (terminal states) are never drawn
    cdf[:, -1] = 1.0  # exact ends keep the flat array non-decreasing across rows
    cdf += np.arange(len(cdf))[:, None]
    return cdf.ravel()


def _draw(cdf: np.ndarray, rows: np.ndarray, width: int, rng: np.random.Generator) -> np.ndarray:
    """One column index per entry of ``rows``, drawn from those rows of the :func:`_offset_cdf` ``cdf``."""
    return np.searchsorted(cdf, rows + rng.random(len(rows)), side="right") - rows * width


def sample_sepsis_rollouts(
    model: SepsisModel | None = None, n_patients: int = 10_000, seed: int = 0, max_steps: int = 20
) -> SepsisRollouts:
    """Roll out ``n_patients`` under the clinicians' policy, all patients in parallel per time step.

    :param model: the MDP (default: :func:`load_sepsis_model`)
    :param n_patients: number of trajectories
    :param seed: seeds the whole draw; the same seed gives the same rollouts
    :param max_steps: time limit in 4-hour steps (20 in the paper); a patient still in care is truncated
    """
    if n_patients < 1 or max_steps < 1:
        raise ValueError(f"need n_patients >= 1 and max_steps >= 1, got {n_patients}, {max_steps}")
    model = model if model is not None else load_sepsis_model()
    rng = np.random.default_rng(seed)
    tx_cdf, pi_cdf, d0_cdf = model.samplers
    n_s, n_a = model.expert_policy.shape
    alive = np.arange(n_patients)
    s = _draw(d0_cdf, np.zeros(n_patients, dtype=np.int64), n_s, rng)
    a = _draw(pi_cdf, s, n_a, rng)
    steps: list[tuple[np.ndarray, ...]] = []
    for t in range(max_steps):
        s_next = _draw(tx_cdf, s * n_a + a, n_s, rng)
        live = s_next < DEATH
        a_next = np.full(len(s), -1)
        a_next[live] = _draw(pi_cdf, s_next[live], n_a, rng)
        steps.append((alive, np.full(len(s), t), s, a, s_next, a_next))
        alive, s, a = alive[live], s_next[live], a_next[live]
        if len(alive) == 0:
            break
    patient, time, s, a, s_next, a_next = (np.concatenate(col) for col in zip(*steps))
    order = np.lexsort((time, patient))  # trajectory after trajectory, in time order
    s, a, s_next, a_next = s[order], a[order], s_next[order], a_next[order]
    ids, lengths = np.arange(n_patients, dtype=np.int64), np.bincount(patient, minlength=n_patients)
    next_fluid = np.where(a_next >= 0, a_next // N_BINS, -1)
    return SepsisRollouts(s, a // N_BINS, a % N_BINS, s_next, next_fluid, patient_ids=ids, lengths=lengths)


def sepsis_feature_names(drop_leaky: bool = False) -> tuple[str, ...]:
    """Names of the observation columns: the centroid features, then ``fluid_bin``."""
    return (*(f for f in SEPSIS_FEATURES if not (drop_leaky and f in LEAKY_FEATURES)), "fluid_bin")


def sepsis_observations(
    model: SepsisModel, state_ids: np.ndarray, fluid_bins: np.ndarray, drop_leaky: bool = False
) -> np.ndarray:
    """(N, 48) float32 observations (46 with ``drop_leaky``) of the given (state, fluid bin) pairs, noiseless."""
    keep = [k for k, f in enumerate(SEPSIS_FEATURES) if not (drop_leaky and f in LEAKY_FEATURES)]
    feats = model.state_cluster_centers[np.asarray(state_ids)][:, keep]
    return np.concatenate([feats, np.asarray(fluid_bins, dtype=np.float64)[:, None]], axis=1).astype(np.float32)


def generate_sepsis_demonstrations(
    n_patients: int = 10_000,
    seed: int = 0,
    jitter: float = 0.0,
    drop_leaky: bool = False,
    max_steps: int = 20,
    model: SepsisModel | None = None,
) -> DemonstrationBuffer:
    """Clinician demonstrations on ICU-Sepsis: observation = centroid features + fluid bin, action = vaso bin.

    Rewards (evaluation only) are ICU-Sepsis's: 1 on survival, 0 otherwise. ``expert_return`` and
    ``random_return`` are the exact survival rates within ``max_steps`` of the clinicians and of uniform
    vasopressors (clinicians' fluids). :func:`sepsis_states` recovers the tabular states of any buffer made
    here (or a split of it).

    :param n_patients: number of trajectories (trajectory ids ``0..n_patients-1``)
    :param seed: seeds the rollouts and, independently, the jitter
    :param jitter: std of Gaussian noise added to the centroid features (not to the fluid bin), per visit
    :param drop_leaky: drop ``max_dose_vaso`` and ``input_4hourly`` (48 -> 46 columns)
    :param max_steps: time limit in 4-hour steps; reaching it truncates (not terminal)
    :param model: the MDP (default: :func:`load_sepsis_model`)
    """
    if jitter < 0:
        raise ValueError(f"jitter must be >= 0, got {jitter}")
    model = model if model is not None else load_sepsis_model()
    ro = sample_sepsis_rollouts(model, n_patients, seed, max_steps)
    noise_rng = np.random.default_rng([seed, 1])  # its own stream: jitter never changes the rollouts
    obs = _noisy(sepsis_observations(model, ro.state_ids, ro.fluid_bins, drop_leaky), jitter, noise_rng)
    term, trunc = ro.terminations, ro.truncations
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]  # inside a trajectory s' is the next row's s
    next_obs[term] = obs[term]  # death / survival: repeat the last patient observation
    last = sepsis_observations(model, ro.next_state_ids[trunc], ro.next_fluid_bins[trunc], drop_leaky)
    next_obs[trunc] = _noisy(last, jitter, noise_rng)
    clin, names = model.clinician_vaso(), sepsis_feature_names(drop_leaky)
    settings = dict(n_patients=n_patients, seed=seed, jitter=jitter, drop_leaky=drop_leaky, max_steps=max_steps)
    return DemonstrationBuffer(
        spaces.Box(-np.inf, np.inf, shape=(len(names),), dtype=np.float32),
        spaces.Discrete(N_BINS),
        observations=obs,
        actions=ro.vaso_bins,
        next_observations=next_obs,
        terminations=term,
        truncations=trunc,
        rewards=ro.rewards,
        trajectory_ids=ro.patient_ids,
        expert_return=survival_rate(model, clin, horizon=max_steps),
        random_return=survival_rate(model, np.full_like(clin, 1.0 / N_BINS), horizon=max_steps),
        metadata={"generator": _GENERATOR, "dataset": "ICU-Sepsis", **settings, "feature_names": list(names)},
    )


def _noisy(obs: np.ndarray, jitter: float, rng: np.random.Generator) -> np.ndarray:
    if jitter > 0:
        obs[:, :-1] += (jitter * rng.standard_normal((len(obs), obs.shape[1] - 1))).astype(np.float32)
    return obs


def sepsis_states(buffer: DemonstrationBuffer, model: SepsisModel | None = None) -> SepsisRollouts:
    """The tabular rollouts behind a buffer made by :func:`generate_sepsis_demonstrations` (or a subset of it).

    The rollouts are regenerated from the seed in the buffer's metadata, then the buffer's trajectories are
    picked by id, so rows line up with ``buffer.flat()`` one to one.
    """
    meta = buffer.metadata
    if meta.get("generator") != _GENERATOR:
        raise ValueError("this buffer was not made by generate_sepsis_demonstrations; its states are unknown")
    full = sample_sepsis_rollouts(model, int(meta["n_patients"]), int(meta["seed"]), int(meta["max_steps"]))
    ro = full.select(buffer.trajectory_ids)
    if not np.array_equal(ro.vaso_bins, buffer.flat()["actions"]):
        raise ValueError("the regenerated rollouts do not match the buffer's actions (different icu-sepsis asset?)")
    return ro


def _joint_policy(
    model: SepsisModel, vaso_policy: np.ndarray | Callable[[np.ndarray], Any], drop_leaky: bool
) -> np.ndarray:
    """``pi(5f + v | s) = p_clin(f | s) * pi_vaso(v | s, f)`` as a (716, 25) table."""
    n = len(model.d_0)
    if callable(vaso_policy):
        s, f = np.divmod(np.arange(N_PATIENT_STATES * N_BINS), N_BINS)
        out = np.asarray(vaso_policy(sepsis_observations(model, s, f, drop_leaky)))
        table = np.full((n, N_BINS, N_BINS), 1.0 / N_BINS)
        probs = np.eye(N_BINS)[out.astype(np.int64)] if out.ndim == 1 else out  # bins or probabilities
        table[:N_PATIENT_STATES] = probs.reshape(-1, N_BINS, N_BINS)
    else:
        arr = np.asarray(vaso_policy)
        if arr.shape == (n, N_BINS) and np.issubdtype(arr.dtype, np.integer):
            arr = np.eye(N_BINS)[arr]  # one deterministic vasopressor bin per (s, f)
        if arr.size != n * N_BINS * N_BINS:
            raise ValueError(
                f"vaso_policy must be (716, 5, 5) or (3580, 5) probabilities or (716, 5) ints, got {arr.shape}"
            )
        table = arr.reshape(n, N_BINS, N_BINS).astype(np.float64)
    rows = table[:N_PATIENT_STATES]
    if np.any(rows < 0) or not np.allclose(rows.sum(axis=2), 1.0, atol=1e-6):
        raise ValueError("vaso_policy must give a probability distribution over the 5 bins for every (s, f)")
    return (model.clinician_fluid()[:, :, None] * table).reshape(n, N_BINS * N_BINS)


def survival_rate(
    model: SepsisModel,
    vaso_policy: np.ndarray | Callable[[np.ndarray], Any],
    horizon: int | None = None,
    drop_leaky: bool = False,
) -> float:
    """Exact probability of reaching survival from ``d_0`` (clinicians' fluids, ``vaso_policy``'s vasopressors).

    ``horizon=None`` (the reference, as the ICU-Sepsis paper's 0.78 for the clinicians) solves the absorbing
    chain ``(I - Q) h = b``; an integer counts only survival reached within that many steps.

    :param model: the MDP
    :param vaso_policy: ``p(v | s, f)`` as a (716, 5, 5) or (716 * 5, 5) table, a (716, 5) int table of
        bins, or a callable mapping (N, obs_dim) observations (built as the generator does, noiseless)
        to (N,) bins or (N, 5) probabilities
    :param horizon: steps allowed, or None for no limit
    :param drop_leaky: the callable's observations lack the leaky columns
    """
    joint = _joint_policy(model, vaso_policy, drop_leaky)
    chain = np.einsum("sa,sat->st", joint[:N_PATIENT_STATES], model.tx_mat[:N_PATIENT_STATES])
    q, b, start = chain[:, :N_PATIENT_STATES], chain[:, SURVIVAL], model.d_0[:N_PATIENT_STATES]
    if horizon is None:
        return float(start @ np.linalg.solve(np.eye(N_PATIENT_STATES) - q, b))
    total, x = 0.0, start
    for _ in range(horizon):  # einsum, not BLAS: small mat-vecs stall on busy multi-threaded BLAS
        total, x = total + float(x @ b), np.einsum("i,ij->j", x, q)
    return total


def _occupancy(model: SepsisModel, max_steps: int | None) -> np.ndarray:
    """(713,) expected visits per patient state under the clinicians (undiscounted, within ``max_steps``)."""
    q = np.einsum("sa,sat->st", model.expert_policy[:N_PATIENT_STATES], model.tx_mat[:N_PATIENT_STATES])
    q, x = q[:, :N_PATIENT_STATES], model.d_0[:N_PATIENT_STATES]
    if max_steps is None:
        return np.linalg.solve(np.eye(N_PATIENT_STATES) - q.T, x)
    visits = np.zeros(N_PATIENT_STATES)
    for _ in range(max_steps):
        visits, x = visits + x, np.einsum("i,ij->j", x, q)
    return visits


def clinician_action_matching_ceiling(model: SepsisModel | None = None, max_steps: int | None = 20) -> dict[str, float]:
    """Best expected top-1 / top-3 vasopressor accuracy of any classifier that sees (s, f), per step.

    The Bayes classifier predicts the most likely bins of ``p(v | s, f)``; its accuracy is averaged over the
    clinicians' undiscounted per-step occupancy of (s, f) within ``max_steps`` (matching is scored on every
    step of the data, so every visit weighs the same). Jittered observations blur states, so this is an upper
    bound for them. ``always_none_top1`` is the score of always predicting "no vasopressor".
    """
    model = model if model is not None else load_sepsis_model()
    rho = _occupancy(model, max_steps)
    joint = np.sort(model.expert_policy[:N_PATIENT_STATES].reshape(-1, N_BINS, N_BINS), axis=2)  # p(f, v | s)
    top1, top3 = joint[:, :, -1].sum(axis=1), joint[:, :, -3:].sum(axis=(1, 2))
    none = model.expert_policy[:N_PATIENT_STATES, ::N_BINS].sum(axis=1)
    return {
        "top1": float(rho @ top1 / rho.sum()),
        "top3": float(rho @ top3 / rho.sum()),
        "always_none_top1": float(rho @ none / rho.sum()),
        "expected_steps": float(rho.sum()),
    }


def empirical_action_matching_ceiling(
    data: DemonstrationBuffer | SepsisRollouts, model: SepsisModel | None = None
) -> dict[str, float]:
    """The Bayes classifier on the given transitions: expected (``top1``, ``top3``) and realised hit rates.

    ``top1_hits`` / ``top3_hits`` are the fractions of the data's actions the classifier gets right: what a
    perfect state-identifying policy would score on this particular data set.
    """
    model = model if model is not None else load_sepsis_model()
    ro = data if isinstance(data, SepsisRollouts) else sepsis_states(data, model)
    cond = model.clinician_vaso()[ro.state_ids, ro.fluid_bins]  # (N, 5)
    # Rank of the data's action among the bins; ties count in its favour (this is a ceiling).
    rank = (cond > cond[np.arange(len(cond)), ro.vaso_bins][:, None]).sum(axis=1)
    top = -np.sort(-cond, axis=1)
    return {
        "top1": float(top[:, 0].mean()),
        "top3": float(top[:, :3].sum(axis=1).mean()),
        "top1_hits": float(np.mean(rank < 1)),
        "top3_hits": float(np.mean(rank < 3)),
    }
