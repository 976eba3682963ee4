"""The rooms keep their rules: what each package imports, checked in fresh interpreters and in the source.

- ``envs/`` (``compass_sb3.envs``) is the simulation: no torch, SB3 or SuperSuit;
- ``policies/`` (``compass_sb3.policies``) is the network: it reads the observation space, never the simulator;
- ``compass_sb3/`` ties both; the heuristics run without torch; the package root loads nothing until asked;
- no import circles among the modules; no argparse namespace below a command's ``main``.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LEARNING_STACK = ("torch", "stable_baselines3", "supersuit")
# Where each installed package name lives in the checkout.
PACKAGE_FOLDERS = {"compass_sb3": ROOT / "compass_sb3", "compass_sb3.envs": ROOT / "envs",
                   "compass_sb3.policies": ROOT / "policies"}  # fmt: skip


def loaded_after(code: str) -> list[str]:
    """The modules in ``sys.modules`` after running ``code`` in a fresh interpreter."""
    script = f"{code}\nimport json, sys\nprint(json.dumps(sorted(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(result.stdout.splitlines()[-1])


def heavy(modules: list[str], names=LEARNING_STACK) -> list[str]:
    return sorted({m.split(".")[0] for m in modules} & set(names))


def test_the_env_module_loads_without_the_learning_stack():
    modules = loaded_after("import compass_sb3.envs.persistent_monitoring_v0")
    assert heavy(modules) == []
    assert not [m for m in modules if m.startswith("compass_sb3.") and not m.startswith(("compass_sb3.envs",
                "compass_sb3.validation"))]  # fmt: skip


def test_an_episode_of_the_env_runs_without_the_learning_stack():
    code = """
import numpy as np
from compass_sb3.envs import persistent_monitoring_v0
env = persistent_monitoring_v0.parallel_env(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=5)
observations, _ = env.reset(seed=0)
while env.agents:
    observations, *_ = env.step({a: int(np.flatnonzero(o["action_mask"])[0]) for a, o in observations.items()})
"""
    assert heavy(loaded_after(code)) == []


def test_the_policies_package_loads_no_env_module():
    for code in ("import compass_sb3.policies", "from compass_sb3.policies import CompassPolicy"):
        modules = loaded_after(code)
        assert not [m for m in modules if m.startswith("compass_sb3.envs")], code
    assert "torch" in loaded_after("from compass_sb3.policies import CompassPolicy")


def test_the_heuristics_play_an_episode_without_torch():
    code = """
from compass_sb3.baselines import HEURISTICS
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.episode import play_episode
for name, make in HEURISTICS.items():
    env = persistent_monitoring_v0.parallel_env(n_nodes=30, k_neighbors=6, n_agents=2, n_targets=2, budget=5)
    assert play_episode(env, make(), seed=0).steps == 5, name
"""
    assert heavy(loaded_after(code)) == []


def test_the_package_root_is_lazy():
    modules = loaded_after("import compass_sb3")
    assert heavy(modules, (*LEARNING_STACK, "gymnasium", "pettingzoo", "numpy")) == []
    assert "torch" in loaded_after("from compass_sb3 import CompassPPO")


# ------------------------------------------------------------------------------------------- the source
def module_name(path: Path) -> str:
    for package, folder in PACKAGE_FOLDERS.items():
        if path.is_relative_to(folder):
            parts = path.relative_to(folder).with_suffix("").parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            return ".".join((package, *parts))
    raise ValueError(path)


def source_files() -> dict[str, Path]:
    files = [p for folder in PACKAGE_FOLDERS.values() for p in folder.rglob("*.py")]
    return {module_name(path): path for path in files}


def module_level_imports(path: Path, name: str) -> set[str]:
    """Absolute names of the modules a file imports at module level (not inside functions or TYPE_CHECKING)."""
    tree = ast.parse(path.read_text())
    imported: set[str] = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in tree.body:
        if isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            imported.add(base)
            imported.update(f"{base}.{alias.name}" for alias in node.names)
    return imported


def all_imports(path: Path) -> set[str]:
    """Top-level and dotted names of every module a file imports anywhere (functions included)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


@pytest.mark.parametrize("name", sorted(n for n in source_files() if n.startswith("compass_sb3.envs")))
def test_env_sources_import_only_the_simulation(name):
    imports = all_imports(source_files()[name])
    forbidden = {i for i in imports if i.split(".")[0] in LEARNING_STACK or i == "argparse"}
    foreign = {i for i in imports if i.startswith("compass_sb3")
               and not i.startswith(("compass_sb3.envs", "compass_sb3.validation"))}  # fmt: skip
    assert not forbidden | foreign, name


@pytest.mark.parametrize("name", sorted(n for n in source_files() if n.startswith("compass_sb3.policies")))
def test_policy_sources_do_not_import_the_simulator(name):
    imports = all_imports(source_files()[name])
    foreign = {i for i in imports if i.startswith("compass_sb3")
               and not i.startswith(("compass_sb3.policies", "compass_sb3.validation"))}  # fmt: skip
    assert not foreign and "supersuit" not in imports, name


def test_there_are_no_import_circles():
    files = source_files()
    graph = {name: {i for i in module_level_imports(path, name) if i in files and i != name}
             for name, path in files.items()}  # fmt: skip
    visiting, done, cycles = set(), set(), []

    def visit(node: str, trail: list[str]) -> None:
        if node in done:
            return
        if node in visiting:
            cycles.append(trail[trail.index(node) :] + [node])
            return
        visiting.add(node)
        for nxt in sorted(graph[node]):
            visit(nxt, [*trail, node])
        visiting.discard(node)
        done.add(node)

    for name in sorted(graph):
        visit(name, [])
    assert cycles == []


def test_no_argparse_namespace_travels_below_main():
    for name, path in source_files().items():
        assert "Namespace" not in path.read_text(), name
