"""The method registry of ``compass eval``: derived from the zoo configs, and loading no torch to list them."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from compass_sb3.evaluation import methods
from compass_sb3.policies import CompassPolicy

ZOO_CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"
# Read from the files' text, without the code under test: ``name=True`` / ``name=False`` in a policy_kwargs string.
BOOLEAN_KEYWORD = re.compile(r"(\w+)=(True|False)\b")


def evaluation_block(path: Path) -> dict:
    return yaml.safe_load(path.read_text())[methods.EVALUATION_BLOCK]


def test_every_zoo_config_is_a_learned_method_named_by_its_file():
    files = sorted(ZOO_CONFIGS.glob("*.yml"))
    assert methods.learned_methods() == tuple(path.stem.removeprefix("compass_") for path in files)
    assert methods.learned_methods() == (
        "compass", "no_presence", "no_presence_distance", "no_spatial_attention", "no_temporal_attention",
        "stamp_star", "stamp_star_no_communication",
    )  # fmt: skip
    assert {m: p.name for m, p in methods.learned_configs().items()} == {
        path.stem.removeprefix("compass_"): path.name for path in files
    }
    assert methods.heuristic_methods() == ("auction", "coverage", "random")


def test_the_switches_are_those_of_each_files_policy_kwargs():
    defaults = {p.name: p.default for p in inspect.signature(CompassPolicy.__init__).parameters.values()}
    written = {
        method: dict(BOOLEAN_KEYWORD.findall(evaluation_block(path)["policy_kwargs"]))
        for method, path in methods.learned_configs().items()
    }
    names = {name for keywords in written.values() for name in keywords}
    assert set(methods.switch_names()) == names == {
        "presence", "nearest_agent_distance", "spatial_attention", "temporal_attention", "share_parameters",
        "centralized_critic",
    }  # fmt: skip
    for method, keywords in written.items():
        expected = {name: keywords[name] == "True" if name in keywords else defaults[name] for name in names}
        assert methods.method_switches(method) == expected, method
        assert methods.method_switches(f"{method}:seed11") == expected  # a variant is its method's architecture
    # The paper's ablations, as Table II names them.
    assert methods.method_switches("compass") == dict.fromkeys(names, True)
    assert {k for k, v in methods.method_switches("no_presence_distance").items() if not v} == {
        "presence", "nearest_agent_distance"
    }  # fmt: skip
    assert {k for k, v in methods.method_switches("stamp_star").items() if not v} == {
        "share_parameters", "centralized_critic"
    }  # fmt: skip


def test_a_methods_env_keywords_are_its_files_communication_only():
    for method, path in methods.learned_configs().items():
        env_kwargs = evaluation_block(path).get("env_kwargs") or {}
        expected = {"communication": env_kwargs["communication"]} if "communication" in env_kwargs else {}
        assert methods.method_env_kwargs(method) == expected, method
        # A training keyword (the reward's info_gain_at) is not the method's: every method is scored alike.
        assert "info_gain_at" in env_kwargs and "info_gain_at" not in methods.method_env_kwargs(method)
    assert methods.method_env_kwargs("stamp_star_no_communication") == {"communication": "none"}
    assert methods.method_env_kwargs("stamp_star_no_communication:seed11") == {"communication": "none"}
    assert methods.method_env_kwargs("random") == {}


def test_labels_order_and_ablations():
    assert set(methods.LABELS) == set(methods.all_methods())  # every method has a label, no label is stale
    assert methods.all_methods() == tuple(methods.LABELS)
    assert methods.ablations() == (
        "compass", "no_presence", "no_presence_distance", "no_spatial_attention", "no_temporal_attention"
    )  # fmt: skip
    assert methods.method_label("stamp_star_no_communication") == "STAMP* (no comm.)"
    assert methods.method_label("compass:seed11") == "COMPASS [seed11]"


@pytest.mark.parametrize(
    "name, known, learned",
    [("compass", True, True), ("compass:seed11", True, True), ("random", True, False), ("random:x", False, False),
     ("compass:a/b", False, False), ("stamp_star_no_comm", False, False), ("nosuch", False, False)],
)  # fmt: skip
def test_method_names_and_variants(name, known, learned):
    assert methods.is_method_name(name) is known
    assert methods.is_learned(name) is learned


def test_importing_the_package_and_listing_the_methods_loads_no_torch():
    code = (
        "import sys\n"
        "import compass_sb3.evaluation as ev\n"
        "assert 'torch' not in sys.modules and 'compass_sb3.envs' not in sys.modules, 'on import'\n"
        "from compass_sb3.evaluation import methods\n"
        "assert len(methods.learned_methods()) == 7 and methods.method_env_kwargs('random') == {}\n"
        "assert callable(ev.main)\n"
        "assert 'torch' not in sys.modules, 'listing the methods'\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_an_evaluation_of_heuristics_loads_no_torch(tmp_path):
    code = (
        "import sys\n"
        "from compass_sb3.evaluation import EvaluationPlan, run_evaluation\n"
        "plan = EvaluationPlan(methods=['random', 'auction'], nodes=[30], agents=[2], n_targets=2, budget=5,\n"
        f"    runs=1, fig3_runs=0, default_setting=(30, 2), out={str(tmp_path)!r}, workers=1, progress=False)\n"
        "assert run_evaluation(plan) == 0\n"
        "assert 'torch' not in sys.modules\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "runs.csv").read_text().count("\n") == 1 + 2
