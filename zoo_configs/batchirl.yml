# BatchIRL hyperparameters, in rl-baselines3-zoo's format: one top-level key per env id plus `default`.
# `python -m sb3_batchirl train --env <ID>` merges `default` with the env's entry, then `-params` overrides
# (`-params tril_kwargs.max_steps:1000`). Values are BatchIRL's own defaults (paper, Appendix Table 2), so
# this file documents every knob rather than tuning any. Nothing here is evaluated as code: activation and
# optimizer names resolve through fixed lists, and a key or type the classes do not accept is an error.
# Keys set on the command line instead: --demos (buffer), --seed, --device, --verbose, -tb.
# rl_zoo3's own train.py (python -m sb3_batchirl.cli.zoo_integration train) reads only the env's entry, not
# `default`: it then runs BatchIRL's class defaults, which are the values below.

default:
  # zoo keys
  n_timesteps: 10              # IRL iterations: learn(total_timesteps) counts iterations, nothing steps an env
  policy: MlpPolicy            # OfflineDDQN's Q-network with a BCQ support mask
  # data
  n_trajectories: null         # keep this many expert trajectories (drawn with --seed); null keeps all
  validation_fraction: 0.3     # held out by trajectory (paper: 70/30)
  gamma: 0.99
  # stopping rules
  n_iterations: 10             # most IRL iterations when learn() gets no budget (paper: 10)
  epsilon: 0.1                 # stop when ||mu_E - mu|| < epsilon
  delta: 0.0                   # stop when the validation action error is below delta
  accuracy_change_tol: 0.05    # stop when validation accuracy changes by < 5% between two IRL policies
  # the loop's parts
  weight_method: discriminator # logistic regression on phi(s, a), expert vs contrast; `max_margin` (the QP
                               # `min ||w||^2 s.t. w.(mu_E - mu_j) >= 1`, with contrast rows), or `projection`
  contrast: [random, "pi0:0.5", "pi0:0.25"]  # rolled out in a dynamics ensemble; null (+ max_margin): the paper
  contrast_kwargs: {}          # horizon 10, n_starts 1000, n_members 5, disagreement_quantile 0.99, ...
  reward_cap_quantile: 0.9     # a gain reward's upper clip: this quantile of w.phi on the data (1.0: largest)
  reward_sign: auto            # `auto` (data ending at goals: cost; by outcomes: centred; else gain), cost, gain, centred
  reward_tail: soft            # below the data's least w.phi: `soft` (a slope back to the data) or `clip` (flat)
  estimator: dsfn              # off-policy mu: `dsfn` (the paper) or `lstd_mu` (baseline)
  features: tril               # phi: `tril` (learned, the paper) or `handmade` (baseline)
  solver_steps: 3000           # offline Double DQN gradient steps per IRL iteration
  tril_kwargs:                 # the TRIL warm start (pi_0 and phi)
    transition_weight: 1.4
    learning_rate: !!float 3e-4
    adam_eps: !!float 1e-4
    batch_size: 64
    max_steps: 50000
    eval_interval: 500
    patience: 5
    tol: !!float 5e-3
    hidden_sizes: [128, 128]
    features_dim: 64
    activation: tanh
    transition_hidden: 128
    cpu_threads: 1
    verbose: 0
  estimator_kwargs:            # DSFN; null takes the `mode`'s value
    net_arch: [64, 64]
    activation_fn: tanh
    learning_rate: null
    adam_eps: !!float 1e-4
    batch_size: 32
    max_steps: 50000
    tau: null
    eval_interval: 500
    patience: 3
    tol: !!float 5e-3
    mode: robust               # `robust` (tree-backup, residual, clamped targets) or `plain` (the paper's)
    trace: null
    residual: null
    support_weight: null       # null: 1.0 for robust (BatchIRL's data are one expert's), 0 for plain
    clip_targets: null
    max_grad_norm: null
    plateau_decay: null
    start_estimate: tree_backup  # mu at the data's start states: `tree_backup` (data's return) or `network`
    refresh_interval: null     # null: 50, or one tree-backup pass per 1000 transitions on more than 50k
    num_threads: 1
    verbose: 0
  solver_kwargs:               # OfflineDDQN, the MDP solver
    learning_rate: !!float 3e-4
    batch_size: 64
    tau: 0.01
    target_update_interval: 1
    max_grad_norm: 10
    behaviour: bcq             # `bcq`, `cql` or `none`
    bcq_threshold: 0.6
    behaviour_steps: null      # BCQ's behaviour network, fitted once before any Q update, then frozen: null = max(3000, 5 passes)
    cql_alpha: 1.0
    cpu_threads: 1
    verbose: 0
  policy_kwargs:               # the solver's Q-network
    net_arch: [128, 128]
    activation_fn: tanh
    optimizer_class: Adam

CartPole-v1:
  n_timesteps: 10
  policy: MlpPolicy

MountainCar-v0:
  n_timesteps: 10
  policy: MlpPolicy

Acrobot-v1:
  n_timesteps: 10
  policy: MlpPolicy
