"""The paper's figures: Fig. 3 (Avg Unc over mission time, from ``runs.csv``) and Fig. 1 (one episode, played)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.episode import play_episode
from compass_sb3.evaluation.methods import all_methods, base_method, method_label
from compass_sb3.evaluation.play import RunSpec, make_team_policy
from compass_sb3.evaluation.tables import select
from compass_sb3.files import atomic_path


def figure3(rows: list[dict[str, Any]], methods: list[str], n_nodes: int, n_agents: int, path: Path) -> None:
    """Avg Unc over mission time at the default setting: mean and a std band per method.

    :param rows: rows of ``runs.csv`` (:func:`read_results`)
    :param methods: the methods to draw
    :param n_nodes: K of the default setting
    :param n_agents: M of the default setting
    :param path: the PNG file to write (atomically)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for method in methods:
        series = [row["unc_over_time"] for row in select(rows, method=method, n_nodes=n_nodes, n_agents=n_agents)]
        if not series:
            continue
        curves = np.stack(series)
        mean, std = curves.mean(0), curves.std(0)
        steps = np.arange(len(mean))
        # one colour per method of all_methods() (ten: matplotlib's cycle, which wraps after C9); a variant dashed
        # in its method's colour
        base = base_method(method)
        color = f"C{all_methods().index(base)}"
        linestyle = "-" if method == base else "--"
        ax.plot(steps, mean, color=color, linestyle=linestyle, label=f"{method_label(method)} ({len(series)} runs)")
        ax.fill_between(steps, mean - std, mean + std, color=color, alpha=0.2)
    ax.set_xlabel("decision step")
    ax.set_ylabel("Avg Unc (GP std near the targets)")
    ax.set_title(f"Average uncertainty over mission time (K={n_nodes}, M={n_agents})")
    ax.grid(alpha=0.3)
    # beside the axes: with ten methods a legend inside covers the bands
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    _save_figure(fig, path)


def figure1(spec: RunSpec, model_path: str | None, path: Path) -> None:
    """One episode: trajectories over the uncertainty map at its end (the paper's Fig. 1, left).

    :param spec: the episode (method, setting, seed, env keywords); the same spec draws the same picture
    :param model_path: the model file of a learned method (None for a heuristic)
    :param path: the PNG file to write (atomically)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from compass_sb3.envs.rendering import draw

    policy = make_team_policy(spec.method, model_path, spec.distinct_destinations)
    env = persistent_monitoring_v0.parallel_env(**spec.env_kwargs(), render_mode="rgb_array")
    try:
        play_episode(env, policy, spec.seed)
        fig = Figure(figsize=(6, 6), dpi=100)
        FigureCanvasAgg(fig)
        scene = env.scene()
        scene.title = f"{method_label(spec.method)}: {scene.title}"
        draw(scene, fig)
    finally:
        env.close()
    _save_figure(fig, path)


def _save_figure(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
