"""Contrast policies rolled out in a learned model, and the two weight steps that use them.

Max-margin IRL against near-expert iterates alone never sees where the data do not go, so nothing makes ``R_w``
low there (Abbeel & Ng's loop started from a random policy; a TRIL warm start removes that contrast). Without the
simulator we restore it: contrast policies (uniform random, ``pi_0`` with a share ``eps`` of random actions, or any
policy a user gives) are rolled out for a few steps from data states in a dynamics ensemble fitted on the
demonstrations (:mod:`sb3_batchirl.dynamics`), stopping where the ensemble disagrees more than it does on held-out
demonstrations (pessimism, as MOPO and CLARE). Their roll-outs feed either

* :func:`contrast_gaps`: rows ``mu_E - mu_c`` for the max-margin QP, beside the iterates' constraints, or
* :func:`~sb3_batchirl.irl.discriminator.discriminator_weights`: a logistic regression, expert against contrast,
  on a basis of its own (by default quadratic in the standardised state, :mod:`sb3_batchirl.features.quadratic`)
  or on ``phi(s, a)``; either way the reward is linear in the features it was fitted on.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_batchirl.common.policies import action_probabilities
from sb3_batchirl.common.preprocessing import obs_array_to_tensor
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.dynamics.ensemble import DynamicsModel, fit_dynamics
from sb3_batchirl.features import MAX_QUADRATIC_OBS_DIM, StateActionFeatures

__all__ = [
    "DEFAULT_CONTRAST",
    "DISCRIMINATOR_FEATURES",
    "ContrastRollouts",
    "ContrastSettings",
    "capped",
    "check_contrast",
    "check_contrast_choice",
    "contrast_gaps",
    "contrast_model",
    "rollout_contrast",
    "rollout_features",
]

#: Uniform random and ``pi_0`` with half and a quarter of its actions random (the prototype's contrast).
DEFAULT_CONTRAST: tuple[str, ...] = ("random", "pi0:0.5", "pi0:0.25")
#: The discriminator's bases: ``"auto"`` is ``"quadratic"`` for ``Box`` observations of at most
#: :data:`~sb3_batchirl.features.MAX_QUADRATIC_OBS_DIM` entries whose actions steer the state, ``"phi"`` otherwise.
DISCRIMINATOR_FEATURES: tuple[str, ...] = ("auto", "quadratic", "phi")


@dataclass(frozen=True)
class ContrastSettings:
    """How contrast roll-outs are made (``BatchIRL(contrast_kwargs=...)`` takes these names).

    :param horizon: most model steps of a roll-out from a data state
    :param n_starts: data states each contrast policy starts from (drawn with the seed)
    :param n_members: members of the dynamics ensemble
    :param dynamics_features: random features of each ensemble member
    :param disagreement_quantile: a roll-out stops once the ensemble disagrees more than on this quantile of the
        held-out demonstrations (pessimism); 1.0 uses their largest disagreement
    :param disagreement_floor: ... or than this many standard deviations of the data's one-step state change,
        whichever is larger. Measured (CartPole, MountainCar): the held-out quantile alone is tiny on such regular
        data, stops most random roll-outs after one step, and the contrast then lacks the states where a random
        policy fails (the random policy outranked the expert with 30% random actions on CartPole); with the floor
        at 1 the ranking held on both
    :param discriminator_l2: L2 penalty of the logistic discriminator (``weight_method="discriminator"``)
    :param discriminator_features: the discriminator's basis, one of :data:`DISCRIMINATOR_FEATURES`: ``"phi"``
        (the IRL feature map) or ``"quadratic"`` (the standardised state and its pairwise products, plus the
        action's one-hot). Measured on fixed-horizon CartPole (100 demonstrations): fresh PPO scored 0.04 (seed
        0) on the reward linear in TRIL's ``phi``, which rose along the cart's position, a direction the contrast
        never varies, and 1.00, 0.40 and 1.00 (seeds 0-2) on the quadratic one. ``"auto"`` takes the quadratic
        basis for ``Box`` observations of at most 64 entries where actions decide where they lead
        (:func:`~sb3_batchirl.irl.data_cues.actions_steer`), else ``phi``
    :param background_share: with a state basis, this share of the contrast's weight goes to background states
        drawn around the expert's (noise-contrastive estimation): every direction then gets a curvature that
        falls off the data, where the roll-outs alone leave some to chance. Measured on fixed-horizon CartPole:
        without it the sign of the cart position's square was a coin toss (the roll-outs barely move the cart),
        and a falling pole that drove the cart away met the reward's upper clip
    :param background_width: the background states' std, in units of the expert states' std per entry
    :param initial_share: this share of the ``n_starts`` roll-outs starts from the trajectories' first states (drawn
        uniformly among them), the rest from any data state drawn uniformly: the contrast then also holds where a
        policy goes from the start, not only where it strays from the expert's path. Measured
        (``benchmarks/contrast_diagnostics.py``, 3 tasks x 10 and 100 demonstrations x seeds 0-4, 1000 simulator
        episodes per policy, the clip): expert > expert with 30% random actions > random in all 30 models at 0.5 and
        in 28 at 0, where random's lead over the expert on Acrobot shrinks from 0.09-0.16 per step to 0.003-0.039. At
        0.5 and the soft tail the reward ranks the three in all 30 (``benchmarks/reward_ranking.py``). Fresh DQN on
        fixed-horizon CartPole (100 demonstrations, 3 seeds) scored 1.00 on the reward at 0.5 and 0.66 at 0
    :param max_fit_transitions: the dynamics ensemble and the discriminator's expert side are fitted on at most
        this many training transitions, and the stopping threshold is calibrated on at most this many held-out
        ones (whole trajectories drawn with the seed; all of them below it, so small data are unaffected). Both
        fits are closed-form passes whose tables grow with the rows (the ensemble's random-feature table is 2 kB a
        transition in float64: 14 GB, and 100 s a pass, on 7e6), while 2e5 rows already pin a 256-feature ridge
        regression and a 67-weight logistic one down
    """

    horizon: int = 10
    n_starts: int = 1000
    n_members: int = 5
    dynamics_features: int = 256
    disagreement_quantile: float = 0.99
    disagreement_floor: float = 1.0
    discriminator_l2: float = 1e-3
    discriminator_features: str = "auto"
    background_share: float = 0.2
    background_width: float = 3.0
    initial_share: float = 0.5
    max_fit_transitions: int = 200_000

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any] | None) -> ContrastSettings:
        """Checked settings from ``contrast_kwargs``; an unknown name or a bad value raises naming it."""
        kwargs = dict(kwargs or {})
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(kwargs) - set(known))
        if unknown:
            raise ValueError(f"contrast_kwargs has unknown names {unknown}; known: {known}")
        settings = cls(**kwargs)
        for name in ("horizon", "n_starts", "n_members", "dynamics_features", "max_fit_transitions"):
            value = getattr(settings, name)
            minimum = 2 if name == "n_members" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(f"contrast_kwargs['{name}'] must be an integer >= {minimum}, got {value!r}")
        inf = float("inf")
        numbers: list[tuple[str, Callable[[float], bool], str]] = [
            ("disagreement_floor", lambda v: v >= 0.0, "a number >= 0 (inf: never stop)"),
            ("disagreement_quantile", lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
            ("discriminator_l2", lambda v: 0.0 <= v < inf, "a finite number >= 0"),
            ("background_share", lambda v: 0.0 <= v < 1.0, "in [0, 1)"),
            ("initial_share", lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
            ("background_width", lambda v: 0.0 < v < inf, "a finite number > 0"),
        ]
        for name, ok, requirement in numbers:
            value = getattr(settings, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not ok(value):
                raise ValueError(f"contrast_kwargs['{name}'] must be {requirement}, got {value!r}")
        if settings.discriminator_features not in DISCRIMINATOR_FEATURES:
            raise ValueError(
                f"contrast_kwargs['discriminator_features'] must be one of {list(DISCRIMINATOR_FEATURES)}, got "
                f"{settings.discriminator_features!r}"
            )
        return settings

    def discriminator_basis(self, observation_space: spaces.Space, steers: Callable[[], bool] | None = None) -> str:
        """``"quadratic"`` or ``"phi"``: :attr:`discriminator_features` with ``"auto"`` resolved for the space and,
        where the space allows the quadratic basis, by ``steers``: whether actions decide where they lead
        (:func:`~sb3_batchirl.irl.data_cues.actions_steer`; a state reward guides an agent only as far as they do).

        :param observation_space: the demonstrations' observation space
        :param steers: asked only for a ``Box`` of at most :data:`~sb3_batchirl.features.MAX_QUADRATIC_OBS_DIM`
            entries under ``"auto"``; None counts as True
        :raises ValueError: ``"quadratic"`` asked for observations that are not a ``Box``
        """
        box = isinstance(observation_space, spaces.Box)
        if self.discriminator_features == "quadratic" and not box:
            raise ValueError(
                "contrast_kwargs['discriminator_features']='quadratic' needs Box observations, got "
                f"{observation_space}; use 'phi' (or 'auto')"
            )
        if self.discriminator_features != "auto":
            return self.discriminator_features
        small = box and int(np.prod(observation_space.shape or (1,))) <= MAX_QUADRATIC_OBS_DIM
        return "quadratic" if small and (steers is None or steers()) else "phi"


def _parse_entry(entry: Any) -> tuple[str, float | None]:
    """``("random", None)``, ``("pi0", eps)`` or ``("user", None)``; bad strings raise naming the entry."""
    if not isinstance(entry, str):
        if callable(entry) or hasattr(entry, "predict") or hasattr(entry, "action_probabilities"):
            return "user", None
        raise ValueError(f"contrast entry {entry!r} is neither a name ('random', 'pi0:EPS') nor a policy")
    if entry == "random":
        return "random", None
    if entry.startswith("pi0:"):
        try:
            eps = float(entry[4:])
        except ValueError:
            eps = float("nan")
        if 0.0 <= eps <= 1.0:
            return "pi0", eps
        raise ValueError(f"contrast entry {entry!r}: the share of random actions after 'pi0:' must be in [0, 1]")
    if entry.startswith("user:"):
        raise ValueError(
            f"contrast entry {entry!r} names a user policy that a saved file cannot hold; pass contrast=[...] with "
            "the policy object again to learn"
        )
    raise ValueError(f"contrast entry {entry!r} is unknown; use 'random', 'pi0:EPS' (EPS in [0, 1]) or a policy")


def check_contrast(contrast: Any, allow_saved_users: bool = False) -> tuple[Any, ...] | None:
    """``contrast`` as a tuple of checked entries (None: the paper's loop, no contrast).

    :param contrast: None, or a non-empty sequence of ``"random"``, ``"pi0:EPS"`` and policies (anything
        :func:`~sb3_batchirl.common.policies.action_probabilities` accepts)
    :param allow_saved_users: accept the ``"user:NAME"`` placeholders a saved file holds (refused by ``learn``)
    """
    if contrast is None:
        return None
    if isinstance(contrast, str) or not isinstance(contrast, Sequence) or len(contrast) == 0:
        raise ValueError(
            f"contrast must be None or a non-empty list such as {list(DEFAULT_CONTRAST)}, got {contrast!r}"
        )
    for entry in contrast:
        if not (allow_saved_users and isinstance(entry, str) and entry.startswith("user:")):
            _parse_entry(entry)
    return tuple(contrast)


def contrast_names(contrast: tuple[Any, ...] | None) -> list[str] | None:
    """JSON-able names of the entries: a user policy becomes ``"user:<its class name>"``."""
    if contrast is None:
        return None
    return [e if isinstance(e, str) else f"user:{type(e).__qualname__}" for e in contrast]


@dataclass(frozen=True)
class ContrastRollouts:
    """The steps of one contrast policy's model roll-outs.

    :param name: the entry's name
    :param observations: (M, *obs_shape) states visited
    :param actions: (M,) the policy's actions there
    :param paired_actions: (M,) uniform random actions paired with the states (the discriminator's contrast)
    :param steps: (M,) model steps from the roll-out's data state (0 is the data state itself)
    :param starts: (M,) the data transition each roll-out started from
    :param stopped: share of roll-outs the disagreement stopped before the horizon
    """

    name: str
    observations: np.ndarray
    actions: np.ndarray
    paired_actions: np.ndarray
    steps: np.ndarray
    starts: np.ndarray
    stopped: float


def capped(buffer: DemonstrationBuffer, settings: ContrastSettings, seed: int | None) -> DemonstrationBuffer:
    """The rows a closed-form fit reads: ``buffer`` itself up to ``settings.max_fit_transitions``, else whole
    trajectories drawn with ``seed`` (0 when None, so a run without a seed still draws the same rows)."""
    return buffer.subsample_transitions(settings.max_fit_transitions, seed=0 if seed is None else seed)


def contrast_model(train: DemonstrationBuffer, settings: ContrastSettings, seed: int | None) -> DynamicsModel:
    """The dynamics ensemble the contrast roll-outs step in, fitted on :func:`capped` rows of ``train``."""
    return fit_dynamics(capped(train, settings, seed), settings.n_members, seed, n_features=settings.dynamics_features)


def _policy_fn(entry: Any, pi0: Any, n_actions: int, rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    kind, eps = _parse_entry(entry)

    def act(obs: np.ndarray) -> np.ndarray:
        uniform = rng.integers(n_actions, size=len(obs))
        if kind == "random":
            return uniform
        if kind == "pi0":
            greedy = action_probabilities(pi0, obs, n_actions).argmax(axis=1)
            return np.where(rng.random(len(obs)) < (eps or 0.0), uniform, greedy)
        probs = action_probabilities(entry, obs, n_actions)  # a user policy, sampled from its own probabilities
        return (np.cumsum(probs, axis=1) < rng.random(len(obs))[:, None]).sum(axis=1).clip(max=n_actions - 1)

    return act


def rollout_contrast(
    contrast: Sequence[Any],
    train: DemonstrationBuffer,
    val: DemonstrationBuffer,
    pi0: Any,
    settings: ContrastSettings,
    seed: int | None,
    model: DynamicsModel | None = None,
) -> list[ContrastRollouts]:
    """Roll every contrast policy out in the model from the same ``n_starts`` data states of ``train``.

    :param contrast: checked entries (see :func:`check_contrast`)
    :param train: the demonstrations the model is fitted on (at most ``settings.max_fit_transitions`` of them, see
        :func:`capped`) and the roll-outs start from (any of them)
    :param val: held-out demonstrations: their disagreement (on at most ``max_fit_transitions``) sets the stopping
        threshold
    :param pi0: the policy behind ``"pi0:EPS"`` entries (TRIL's)
    :param settings: horizon, number of starts, ensemble size, stopping quantile
    :param seed: seeds the ensemble, the starts and every random action
    :param model: a dynamics model to use instead of fitting an ensemble (an exact one in tests)
    """
    if model is None:
        model = contrast_model(train, settings, seed)
    rng = np.random.default_rng(seed)
    held_out = capped(val, settings, seed).flat()
    _, _, calibration = model.step(held_out["observations"], held_out["actions"], rng)
    finite = calibration[np.isfinite(calibration)]
    quantile = float(np.quantile(finite, settings.disagreement_quantile)) if finite.size else 0.0
    threshold = max(quantile, float(settings.disagreement_floor))
    flat = train.flat()
    starts = rng.integers(train.n_transitions, size=settings.n_starts)
    n_initial = round(settings.initial_share * settings.n_starts)
    if n_initial:  # drawn only then, so that a share of 0 leaves every other draw as it was
        starts[:n_initial] = train.traj_starts[rng.integers(train.n_trajectories, size=n_initial)]
    out = []
    for entry, name in zip(contrast, contrast_names(tuple(contrast)) or [], strict=True):
        act = _policy_fn(entry, pi0, train.n_actions, rng)
        obs, alive_idx = flat["observations"][starts], np.arange(len(starts))
        rows: dict[str, list[np.ndarray]] = {"obs": [], "act": [], "paired": [], "step": [], "start": []}
        stopped = 0
        for t in range(settings.horizon):
            actions = act(obs)
            for key, value in (("obs", obs), ("act", actions), ("step", np.full(len(obs), t))):
                rows[key].append(value)
            rows["paired"].append(rng.integers(train.n_actions, size=len(obs)))
            rows["start"].append(starts[alive_idx])
            if t == settings.horizon - 1:
                break
            nxt, done, disagreement = model.step(obs, actions, rng)
            unsure = disagreement > threshold  # pessimism: the next state is not trusted, the roll-out ends here
            stopped += int(np.sum(unsure & ~done))
            keep = ~(done | unsure)
            obs, alive_idx = nxt[keep], alive_idx[keep]
            if len(obs) == 0:
                break
        out.append(
            ContrastRollouts(
                name,
                np.concatenate(rows["obs"]),
                np.concatenate(rows["act"]).astype(np.int64),
                np.concatenate(rows["paired"]).astype(np.int64),
                np.concatenate(rows["step"]),
                np.concatenate(rows["start"]),
                stopped / len(starts),
            )
        )
    return out


def rollout_features(
    feature_map: StateActionFeatures, space: spaces.Space, obs: np.ndarray, actions: np.ndarray
) -> np.ndarray:
    """``phi(obs, actions)`` as float64 NumPy rows, evaluated where ``feature_map`` lives."""
    device = next(iter([*feature_map.parameters(), *feature_map.buffers()]), th.zeros(())).device
    tensor = obs_array_to_tensor(np.asarray(obs), space, device)
    return feature_map(tensor, th.as_tensor(actions, device=device)).double().cpu().numpy()


def _expert_continuations(train: DemonstrationBuffer, starts: np.ndarray, horizon: int) -> tuple[np.ndarray, ...]:
    """Data indices and steps of the expert's own next ``horizon`` transitions from each start (within its
    trajectory): the expert's side of every contrast gap."""
    ends = np.repeat(train.traj_ends, train.trajectory_lengths())[starts]
    idx = starts[:, None] + np.arange(horizon)[None, :]
    valid = idx < ends[:, None]
    return idx[valid], np.broadcast_to(np.arange(horizon), idx.shape)[valid]


def contrast_gaps(
    rollouts: Sequence[ContrastRollouts],
    train: DemonstrationBuffer,
    feature_map: StateActionFeatures,
    gamma: float,
    horizon: int,
) -> np.ndarray:
    """Rows ``mu_E - mu_c`` for the max-margin QP, one per contrast policy: (k, d).

    Both sides are discounted ``horizon``-step feature sums from the same data states, the expert's from its own
    continuation in the data, the contrast's from its model roll-outs; each is averaged per discounted step (a
    roll-out stopped early contributes the steps it trusted) and scaled to the discounted length of ``mu_E``'s
    trajectories, so a contrast gap is in the units of the iterates' ``mu_E - mu_j``.
    """
    lengths = train.trajectory_lengths()
    scale = float(np.mean((1.0 - gamma ** lengths.astype(np.float64)) / (1.0 - gamma))) if gamma < 1 else lengths.mean()
    flat = train.flat()
    space = train.observation_space
    gaps = []
    for roll in rollouts:
        idx, steps = _expert_continuations(train, np.unique(roll.starts), horizon)
        expert = rollout_features(feature_map, space, flat["observations"][idx], flat["actions"][idx])
        discount_e = gamma ** steps.astype(np.float64)
        mu_e = discount_e @ expert / discount_e.sum()
        phi = rollout_features(feature_map, space, roll.observations, roll.actions)
        discount_c = gamma ** roll.steps.astype(np.float64)
        gaps.append(scale * (mu_e - discount_c @ phi / discount_c.sum()))
    return np.array(gaps)


def check_contrast_choice(weight_method: str, contrast: Any, contrast_kwargs: Any) -> tuple[Any, ...] | None:
    """BatchIRL's checked contrast entries; refuses combinations that would ignore them or need them."""
    checked = check_contrast(contrast, allow_saved_users=True)
    ContrastSettings.from_kwargs(contrast_kwargs)
    if weight_method == "discriminator" and checked is None:
        raise ValueError(
            "weight_method='discriminator' needs contrast policies: pass contrast=[...], or, for the paper's loop, "
            "contrast=None with weight_method='max_margin'"
        )
    if weight_method == "projection" and checked is not None:
        raise ValueError("weight_method='projection' does not use contrast policies: pass contrast=None")
    return checked
