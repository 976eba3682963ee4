"""rl-baselines3-zoo hyperparameter files of compass_sb3 (installed as ``compass_sb3.zoo_configs``)."""
