# Online agents of the reward-transfer benchmark (python -m benchmarks.transfer).
# Top level: the algorithm (`dqn`, `ppo`); below it rl-baselines3-zoo's format, one key per env id.
# Values are rl-baselines3-zoo's tuned hyperparameters (hyperparams/dqn.yml and hyperparams/ppo.yml), transcribed,
# not re-tuned: the agents are fixed, so a score measures the reward, not tuning on it. As in the zoo:
#   n_timesteps   training budget (the benchmark multiplies it by --timesteps-scale)
#   n_envs        parallel envs (default 1)
#   normalize     wrap in VecNormalize (observations and rewards, with the agent's gamma)
#   lin_<x>       a schedule decaying linearly from x to 0 over training
# `policy_kwargs` is a mapping, never a string to evaluate. The changed-dynamics variants use their original's entry.
dqn:
  CartPole-v1:
    n_timesteps: !!float 5e4
    policy: MlpPolicy
    learning_rate: !!float 2.3e-3
    batch_size: 64
    buffer_size: 100000
    learning_starts: 1000
    gamma: 0.99
    target_update_interval: 10
    train_freq: 256
    gradient_steps: 128
    exploration_fraction: 0.16
    exploration_final_eps: 0.04
    policy_kwargs:
      net_arch: [256, 256]

  MountainCar-v0:
    n_timesteps: !!float 1.2e5
    policy: MlpPolicy
    learning_rate: !!float 4e-3
    batch_size: 128
    buffer_size: 10000
    learning_starts: 1000
    gamma: 0.98
    target_update_interval: 600
    train_freq: 16
    gradient_steps: 8
    exploration_fraction: 0.2
    exploration_final_eps: 0.07
    policy_kwargs:
      net_arch: [256, 256]

  Acrobot-v1:
    n_timesteps: !!float 1e5
    policy: MlpPolicy
    learning_rate: !!float 6.3e-4
    batch_size: 128
    buffer_size: 50000
    learning_starts: 0
    gamma: 0.99
    target_update_interval: 250
    train_freq: 4
    gradient_steps: -1
    exploration_fraction: 0.12
    exploration_final_eps: 0.1
    policy_kwargs:
      net_arch: [256, 256]

ppo:
  CartPole-v1:
    n_envs: 8
    n_timesteps: !!float 1e5
    policy: MlpPolicy
    n_steps: 32
    batch_size: 256
    gae_lambda: 0.8
    gamma: 0.98
    n_epochs: 20
    ent_coef: 0.0
    learning_rate: lin_0.001
    clip_range: lin_0.2

  MountainCar-v0:
    normalize: true
    n_envs: 16
    n_timesteps: !!float 1e6
    policy: MlpPolicy
    n_steps: 16
    gae_lambda: 0.98
    gamma: 0.99
    n_epochs: 4
    ent_coef: 0.0

  Acrobot-v1:
    normalize: true
    n_envs: 16
    n_timesteps: !!float 1e6
    policy: MlpPolicy
    n_steps: 256
    gae_lambda: 0.94
    gamma: 0.99
    n_epochs: 4
    ent_coef: 0.0
