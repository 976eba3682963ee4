# STAMP* as the paper defines it (Section V-A): one network per agent, no parameter sharing, no centralized critic,
# and no communication: each agent observes the GP of its own measurements and its own position only (env keyword
# communication: none; docs/environment.md). Same blocks as stamp_star.yml with that env keyword.
#   compass train --algo compass_ppo --env <block id> -conf zoo_configs/stamp_star_no_communication.yml -tb runs

# The paper's default setting (K=200, M=3, N=8, B=30) at the paper's scale: 16 envs, T=100, Adam 1e-4 decayed
# exponentially, GAE 0.99/0.95, clip 0.2; a larger network and more epochs, for a GPU machine.
PersistentMonitoring-v0:
  n_envs: 16
  n_timesteps: !!float 1e7
  policy: 'CompassPolicy'
  policy_kwargs: "dict(d_model=128, n_heads=4, n_layers=1, share_parameters=False, centralized_critic=False)"
  n_steps: 100
  batch_size: 240
  n_epochs: 4
  learning_rate: !!float 1e-4
  lr_decay: 0.1
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  curriculum: true
  curriculum_steps: 1800000
  reward_scale: 0.1
  env_kwargs:
    info_gain_at: targets
    communication: none

# The same setting sized for 2 CPU cores (a network and a belief per agent: about 120 agent-steps/s beside another
# run): a smaller network, 2 epochs, 1M agent steps, the paper's curriculum compressed to its first half (docs/zoo.md).
PersistentMonitoringCPU-v0:
  n_envs: 16
  n_timesteps: !!float 1e6
  policy: 'CompassPolicy'
  policy_kwargs: "dict(d_model=64, n_heads=4, n_layers=1, share_parameters=False, centralized_critic=False)"
  n_steps: 100
  batch_size: 240
  n_epochs: 2
  learning_rate: !!float 1e-4
  lr_decay: 0.1
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  curriculum: true
  curriculum_steps: 500000
  reward_scale: 0.1
  env_kwargs:
    info_gain_at: targets
    communication: none

# A tiny setting (K=30, M=2, N=2, B=10) for smoke runs: seconds on a laptop.
PersistentMonitoringTiny-v0:
  n_envs: 4
  n_timesteps: 2000
  policy: 'CompassPolicy'
  policy_kwargs: "dict(d_model=32, n_heads=2, share_parameters=False, centralized_critic=False)"
  n_steps: 20
  batch_size: 40
  n_epochs: 2
  learning_rate: !!float 3e-4
  lr_decay: 1.0
  curriculum_steps: 2000
  reward_scale: 1.0
  env_kwargs:
    communication: none
