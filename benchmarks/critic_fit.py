"""How much of the return a trained model's critic explains, against a linear fit on the remaining budget alone.

Collects rollouts with the model's own ``collect_rollouts`` (its reward scale and curriculum weights, sampled moves)
on training-like episodes (``--seed``, away from the evaluation seeds), then prints:

- the explained variance of the critic against the GAE returns (what SB3 logs as ``train/explained_variance``);
- the Monte Carlo return of every step whose episode lies inside the rollouts (of the rewards as SB3's buffer holds
  them: at a truncation SB3 adds the discounted value of the last state), and the explained variance of the
  critic and of a linear fit on the remaining budget (the last entry of ``state``) against it, on held-out teams;
- within each remaining budget (each level's mean taken out of the return and the critic): the explained variance
  of the critic, and of a linear fit on the distance from each target to its nearest agent (sorted, from ``state``),
  on held-out teams: how much of the return the state explains beyond the time left;
- the value the rewards' mean rate would give if they went on after the mission, as SB3's bootstrap at a truncation
  assumes (mean reward / (1 - gamma));
- within each remaining budget of two or more steps, the return's std against what independent rewards with the
  same std per step would give (discounted, the last step left out): larger means consecutive rewards correlate;
- per remaining budget: the mean reward, the mean return and the critic's mean value.

    python benchmarks/critic_fit.py models/compass_k200_m3.zip --conf zoo_configs/compass.yml
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import LinearRegression
from stable_baselines3.common.utils import explained_variance

from compass_sb3.ppo import CompassPPO
from compass_sb3.train import build_vec_env
from compass_sb3.arguments import positive_int
from compass_sb3.zoo import load_hyperparameters, parse_override


def monte_carlo_returns(rewards: np.ndarray, starts: np.ndarray, gamma: float) -> np.ndarray:
    """(T, E) discounted returns to each episode's end; NaN where the episode is cut by the rollouts' ends."""
    n_steps, n_envs = rewards.shape
    returns = np.full((n_steps, n_envs), np.nan)
    for e in range(n_envs):
        bounds = [t for t in range(n_steps) if starts[t, e]] + [n_steps]
        for begin, end in zip(bounds[:-1], bounds[1:], strict=True):
            if end == n_steps:
                break  # the last episode goes on after the rollouts
            g = 0.0
            for t in range(end - 1, begin - 1, -1):
                g = rewards[t, e] + gamma * g
                returns[t, e] = g
    return returns


def within_level(values: np.ndarray, levels: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """``values`` less the mean of the ``fitted`` entries at their level."""
    out = values.astype(np.float64)
    for level in np.unique(levels):
        chosen = levels == level
        out[chosen] -= values[chosen & fitted].mean()
    return out


def nearest_agent_distances(state: np.ndarray, n_targets: int, n_agents: int) -> np.ndarray:
    """(S, N) each target's distance to its nearest agent, sorted, from the env's ``state`` layout."""
    targets = state[:, : 2 * n_targets].reshape(-1, n_targets, 1, 2)
    agents = state[:, 4 * n_targets : 4 * n_targets + 2 * n_agents].reshape(-1, 1, n_agents, 2)
    return np.sort(np.linalg.norm(targets - agents, axis=-1).min(2), axis=1)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="a CompassPPO .zip")
    parser.add_argument("--conf", type=Path, required=True, help="the zoo config the model was trained with")
    parser.add_argument("--env", default="PersistentMonitoringCPU-v0", help="its block")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY:VALUE", help="env keywords to override")
    parser.add_argument("--teams", type=positive_int, default=16, help="env copies (teams)")
    parser.add_argument("--rollouts", type=positive_int, default=2, help="rollouts of the model's n_steps")
    parser.add_argument("--seed", type=int, default=777, help="env seed")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    config = load_hyperparameters(args.conf, args.env)
    config.env_kwargs.update(parse_override(args.env_kwargs, "--env-kwargs"))
    env = build_vec_env(config, args.teams, seed=args.seed)
    budget_steps, n_targets, n_agents = (env.get_attr(name)[0] for name in ("budget", "n_targets", "n_agents"))
    model = CompassPPO.load(args.model, env=env, device="cpu", tensorboard_log=None)
    _, callback = model._setup_learn(10**9, None)
    callback.on_training_start({}, {})
    buffer = model.rollout_buffer
    parts: dict[str, list[np.ndarray]] = {"values": [], "rewards": [], "starts": [], "state": []}
    for _ in range(args.rollouts):
        model.collect_rollouts(model.env, callback, buffer, model.n_steps)
        gae_fit = explained_variance(buffer.values.ravel(), buffer.returns.ravel())
        print(f"EV of the critic against the GAE returns: {gae_fit:.3f}")
        parts["values"].append(buffer.values.copy())
        parts["rewards"].append(buffer.rewards.copy())
        parts["starts"].append(buffer.episode_starts.copy())
        parts["state"].append(buffer.observations["state"].copy())
    values, rewards, starts, state = (np.concatenate(parts[k]) for k in ("values", "rewards", "starts", "state"))
    env.close()

    returns = monte_carlo_returns(rewards, starts, model.gamma)
    full = ~np.isnan(returns)
    team = np.broadcast_to(np.arange(returns.shape[1]) // model.team_size, returns.shape)[full]
    held_out = team % 2 == 1
    y, v, r, s = returns[full], values[full], rewards[full], state[full]
    b = s[:, -1:]
    fit = LinearRegression().fit(b[~held_out], y[~held_out])
    print(f"steps with a whole episode: {full.sum()} of {full.size}; return mean {y.mean():.3f}, std {y.std():.3f}")
    critic_fit = explained_variance(v[held_out], y[held_out])
    budget_fit = explained_variance(fit.predict(b[held_out]), y[held_out])
    print(f"EV against the return, held-out teams: critic {critic_fit:.3f}, linear fit on the remaining budget "
          f"{budget_fit:.3f}")  # fmt: skip
    print(f"critic's mean error (value - return): {(v - y).mean():+.3f}")
    remaining = np.round(b[:, 0] * budget_steps).astype(int)
    y_within, v_within = within_level(y, remaining, ~held_out), within_level(v, remaining, ~held_out)
    distances = nearest_agent_distances(s, n_targets, n_agents)
    distance_fit = LinearRegression().fit(distances[~held_out], y_within[~held_out])
    critic_within = explained_variance(v_within[held_out], y_within[held_out])
    distance_within = explained_variance(distance_fit.predict(distances[held_out]), y_within[held_out])
    print(f"within each remaining budget (return std {y_within.std():.3f}), EV on held-out teams: critic "
          f"{critic_within:.3f}, linear fit on the target-to-agent distances {distance_within:.3f}")  # fmt: skip
    in_mission = remaining > 1  # the last step's reward holds SB3's bootstrap
    mean_reward, reward_std = r[in_mission].mean(), r[in_mission].std()
    continued = mean_reward / (1 - model.gamma)
    print(f"mean reward {mean_reward:.3f} (std {reward_std:.3f}); the value if it went on after the mission: "
          f"{continued:.1f}")  # fmt: skip
    levels = sorted(set(remaining[in_mission]))
    observed = np.mean([y_within[remaining == n].var() for n in levels])
    independent = np.mean([reward_std**2 * (model.gamma ** (2 * np.arange(n - 1))).sum() for n in levels])
    print(f"within each remaining budget of 2+ steps, return std {np.sqrt(observed):.3f}; independent rewards of "
          f"that std before the last step would give {np.sqrt(independent):.3f}")  # fmt: skip
    print("remaining budget | mean reward | mean return | critic's mean value")
    for n in sorted(set(remaining), reverse=True):
        chosen = remaining == n
        print(f"{n:16d} | {r[chosen].mean():11.3f} | {y[chosen].mean():11.3f} | {v[chosen].mean():19.3f}")


if __name__ == "__main__":
    main()
