"""Pictures of a monitoring episode: graph, agents and their trajectories, true targets, an uncertainty map.

Matplotlib is imported only when a frame is drawn, so that training never pays for it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# Resolution of the uncertainty map drawn under the graph (its points: ``metrics.metric_grid(MAP_RESOLUTION)``).
MAP_RESOLUTION = 60
AGENT_COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink")


@dataclass
class Scene:
    """What one frame shows.

    :param positions: (K, 2) node coordinates
    :param neighbors: (K, A) neighbour indices
    :param neighbor_mask: (K, A) real-neighbour mask
    :param trajectories: per agent, the nodes visited so far
    :param target_positions: (N, 2) true target positions
    :param uncertainty: (R, R) GP standard deviation on a regular grid (row = y)
    :param sensing_radius: radius of the sensing discs
    :param title: the figure title
    """

    positions: np.ndarray
    neighbors: np.ndarray
    neighbor_mask: np.ndarray
    trajectories: list[list[int]]
    target_positions: np.ndarray
    uncertainty: np.ndarray
    sensing_radius: float
    title: str


def draw(scene: Scene, figure: Figure | None = None) -> np.ndarray:
    """Draw ``scene`` (on ``figure`` if given, else a new Agg figure) and return it as an (H, W, 3) uint8 image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = figure
    if fig is None:
        fig = Figure(figsize=(6, 6), dpi=100)
        FigureCanvasAgg(fig)
    fig.clear()
    ax = fig.add_axes((0.02, 0.07, 0.84, 0.85))  # room below for the legend, which inside would hide targets
    colorbar_ax = fig.add_axes((0.88, 0.1, 0.03, 0.74))
    image = ax.imshow(
        scene.uncertainty, origin="lower", extent=(0, 1, 0, 1), cmap="viridis", vmin=0.0, vmax=1.0, alpha=0.85
    )
    fig.colorbar(image, cax=colorbar_ax, label="GP std")
    ends = scene.neighbors[scene.neighbor_mask]
    starts = np.repeat(np.arange(len(scene.positions)), scene.neighbor_mask.sum(1))
    edges = np.stack([scene.positions[starts], scene.positions[ends]], axis=1)
    # a list of (2, 2) segments: the stub types segments as a Sequence, which an (E, 2, 2) array is not
    ax.add_collection(LineCollection(list(edges), colors="white", linewidths=0.3, alpha=0.35))
    # x and y named (not *positions.T), so that the type checker sees which arguments they fill
    node_x, node_y = scene.positions.T
    ax.scatter(node_x, node_y, s=6, c="white", alpha=0.7, zorder=2)
    for m, path in enumerate(scene.trajectories):
        colour = AGENT_COLOURS[m % len(AGENT_COLOURS)]
        xy = scene.positions[path]
        ax.plot(*xy.T, "-", color=colour, linewidth=1.6, zorder=3)
        ax.add_patch(Circle(xy[-1], scene.sensing_radius, fill=False, color=colour, linewidth=1.2, zorder=3))
        ax.scatter(xy[-1, 0], xy[-1, 1], s=60, color=colour, edgecolors="black", zorder=4, label=f"agent {m}")
    target_x, target_y = scene.target_positions.T
    ax.scatter(target_x, target_y, marker="*", s=140, c="yellow", edgecolors="black", zorder=5, label="targets")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(scene.title)
    ax.legend(
        loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=len(scene.trajectories) + 1, fontsize=7, frameon=False
    )
    # Agg draws it: the canvas made above, or pyplot's in human mode (its Agg-based backends)
    canvas = cast(FigureCanvasAgg, fig.canvas)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
