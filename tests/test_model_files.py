"""Model files from others: checked before loading, no pickled code of theirs runs, the shipped ones are as listed."""

import base64
import json
import pickle
import shutil
import zipfile
from collections import deque
from pathlib import Path

import pytest
import torch

from compass_sb3 import CompassPPO
from compass_sb3.envs import persistent_monitoring_v0
from compass_sb3.manifest import MODELS_DIR, shipped_model
from compass_sb3.model_files import SERIALIZED, load_model, read_data, rebuilt_entries

SHIPPED = shipped_model("compass")


class TouchFile:
    """A pickle that creates a file when unpickled: what a crafted ``:serialized:`` entry can do."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


def rewrite_data(source: Path, target: Path, change) -> Path:
    """A copy of a model file whose ``data`` JSON is passed through ``change``."""
    with zipfile.ZipFile(source) as archive, zipfile.ZipFile(target, "w") as out:
        for name in archive.namelist():
            content = archive.read(name)
            if name == "data":
                data = json.loads(content)
                change(data)
                content = json.dumps(data).encode()
            out.writestr(name, content)
    return target


def crafted(source: Path, target: Path, key: str, marker: Path) -> Path:
    payload = base64.b64encode(pickle.dumps(TouchFile(marker))).decode()

    def change(data):
        data[key] = {":type:": "<class 'object'>", ":serialized:": payload}

    return rewrite_data(source, target, change)


def test_the_crafted_file_would_run_code_under_a_plain_sb3_load(tmp_path):
    # the threat is real: SB3's own load (CompassPPO.load with trusted=True) unpickles the entry
    marker = tmp_path / "PWNED"
    path = crafted(SHIPPED, tmp_path / "crafted.zip", "something_extra", marker)
    CompassPPO.load(path, device="cpu", trusted=True)
    assert marker.exists()


def test_compass_ppo_load_refuses_the_crafted_file_without_running(tmp_path):
    marker = tmp_path / "PWNED"
    path = crafted(SHIPPED, tmp_path / "crafted.zip", "something_extra", marker)
    with pytest.raises(ValueError, match=r"data entry 'something_extra' holds pickled Python"):
        CompassPPO.load(path, device="cpu")
    assert not marker.exists()


def test_compass_ppo_load_refuses_a_keyword_it_does_not_take():
    with pytest.raises(ValueError, match=r"^load: \['gama'\] are not keywords of CompassPPO"):
        CompassPPO.load(SHIPPED, device="cpu", gama=0.5)
    assert CompassPPO.load(SHIPPED, device="cpu", gamma=0.5).gamma == 0.5


@pytest.mark.parametrize("key", ["something_extra", "observation_space", "policy_class"])
def test_a_crafted_serialized_entry_is_refused_without_running(tmp_path, key):
    marker = tmp_path / "PWNED"
    path = crafted(SHIPPED, tmp_path / "crafted.zip", key, marker)
    with pytest.raises(ValueError, match=rf"data entry '{key}'"):
        load_model(path)
    assert not marker.exists()


def test_the_shipped_model_loads_as_sb3_loads_it():
    safe, plain = load_model(SHIPPED), CompassPPO.load(SHIPPED, device="cpu", trusted=True)  # unpickled
    assert safe.observation_space == plain.observation_space and safe.action_space == plain.action_space
    assert type(safe.policy) is type(plain.policy) and type(safe.rollout_buffer) is type(plain.rollout_buffer)
    for progress in (1.0, 0.5, 0.0):
        assert safe.lr_schedule(progress) == pytest.approx(plain.lr_schedule(progress))
        assert safe.clip_range(progress) == pytest.approx(plain.clip_range(progress))
    assert safe.schedule == plain.schedule and safe.ep_info_buffer.maxlen == plain.ep_info_buffer.maxlen
    for (name, a), (_, b) in zip(safe.policy.state_dict().items(), plain.policy.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    env = persistent_monitoring_v0.parallel_env(n_nodes=200, n_agents=3, n_targets=8, info_gain_at="targets")
    observations, _ = env.reset(seed=0)
    assert safe.act(observations) == plain.act(observations)


def test_every_pickled_entry_of_every_shipped_model_is_rebuilt_as_sb3_unpickles_it():
    from stable_baselines3.common.save_util import load_from_zip_file

    for path in sorted(MODELS_DIR.glob("*.zip")):
        rebuilt = rebuilt_entries(path)
        unpickled, _, _ = load_from_zip_file(path, device="cpu")  # SB3's own load (the shipped files are ours)
        pickled = {key for key, entry in read_data(path).items() if isinstance(entry, dict) and SERIALIZED in entry}
        assert set(rebuilt) == pickled, path
        for key, value in rebuilt.items():
            expected = unpickled[key]
            if isinstance(value, deque):  # the episode statistics start afresh, with the saved length
                assert value.maxlen == expected.maxlen and not value, (path, key)
            elif callable(value) and not isinstance(value, type):  # a schedule
                assert [value(p) for p in (1.0, 0.5, 0.0)] == pytest.approx([expected(p) for p in (1.0, 0.5, 0.0)])
            else:
                assert value == expected, (path, key)


def test_a_linear_schedule_from_a_lin_config_is_rebuilt(tmp_path):
    from stable_baselines3.common.utils import LinearSchedule

    from compass_sb3 import make_vec_env

    vec_env = make_vec_env(1, dict(n_nodes=20, k_neighbors=4, n_agents=2, n_targets=1, budget=4), seed=0)
    model = CompassPPO("CompassPolicy", vec_env, n_steps=4, batch_size=8, learning_rate=LinearSchedule(3e-4, 0, 1),
                       clip_range=LinearSchedule(0.2, 0, 1), policy_kwargs=dict(d_model=16, n_heads=2))  # fmt: skip
    model.save(tmp_path / "lin.zip")
    loaded = load_model(tmp_path / "lin.zip")
    for progress in (1.0, 0.25):
        assert loaded.lr_schedule(progress) == pytest.approx(model.lr_schedule(progress))
        assert loaded.clip_range(progress) == pytest.approx(model.clip_range(progress))


def test_a_tampered_shipped_model_is_refused(tmp_path, monkeypatch):
    import compass_sb3.manifest as manifest
    import compass_sb3.model_files as model_files

    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(MODELS_DIR / "manifest.json", folder / "manifest.json")
    shutil.copy(SHIPPED, folder / SHIPPED.name)
    monkeypatch.setattr(manifest, "MODELS_DIR", folder)
    monkeypatch.setattr(model_files, "MODELS_DIR", folder)
    load_model(folder / SHIPPED.name)  # as listed
    with open(folder / SHIPPED.name, "ab") as stream:
        stream.write(b"\0")
    with pytest.raises(ValueError, match="the manifest says"):
        load_model(folder / SHIPPED.name)
    shutil.copy(SHIPPED, folder / "unlisted.zip")
    with pytest.raises(ValueError, match="does not list"):
        load_model(folder / "unlisted.zip")


@pytest.mark.parametrize(
    "content, match",
    [(b"not a zip", "not a zip archive"), (None, "no 'data' entry"), (b"{]", "not JSON")],
    ids=["not-zip", "no-data", "bad-json"],
)
def test_files_that_are_no_models_get_one_line(tmp_path, content, match):
    path = tmp_path / "model.zip"
    if content == b"not a zip":
        path.write_bytes(content)
    else:
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("other" if content is None else "data", content or b"")
    with pytest.raises(ValueError, match=match) as refused:
        load_model(path)
    with pytest.raises(ValueError, match="no such model file") as missing:
        load_model(tmp_path / "missing.zip")
    assert "\n" not in str(refused.value) and "\n" not in str(missing.value)


def test_compass_enjoy_prints_the_manifests_sha256(tmp_path, capsys):
    from compass_sb3.enjoy import main

    entry = next(e for e in json.loads((MODELS_DIR / "manifest.json").read_text()) if e["file"] == SHIPPED.name)
    main(["-i", str(SHIPPED), "-n", "1", "-o", str(tmp_path), "--env-kwargs", "budget:2"])
    assert f"model {SHIPPED} sha256 {entry['sha256']}" in capsys.readouterr().out.splitlines()


def test_compass_export_refuses_a_crafted_file_without_running(tmp_path):
    from compass_sb3.export import main

    marker, out = tmp_path / "PWNED", tmp_path / "policy.onnx"
    path = crafted(SHIPPED, tmp_path / "crafted.zip", "something_extra", marker)
    with pytest.raises(SystemExit, match=r"^compass export: error: .*data entry 'something_extra'"):
        main([str(path), "--out", str(out)])
    assert not marker.exists() and not out.exists()


def test_a_model_with_sb3s_dict_policy_loads_checked(tmp_path):
    from stable_baselines3.common.policies import MultiInputActorCriticPolicy

    from compass_sb3 import make_vec_env

    vec_env = make_vec_env(1, dict(n_nodes=3, k_neighbors=2, n_agents=2, n_targets=1, budget=3), seed=0)
    CompassPPO("MultiInputPolicy", vec_env, n_steps=4, batch_size=4).save(tmp_path / "mlp.zip")
    assert type(CompassPPO.load(tmp_path / "mlp.zip", device="cpu").policy) is MultiInputActorCriticPolicy


def test_what_a_user_saves_loads_checked(tmp_path):
    from compass_sb3 import make_vec_env

    vec_env = make_vec_env(1, dict(n_nodes=20, k_neighbors=4, n_agents=2, n_targets=1, budget=4), seed=0)
    tiny = dict(n_steps=4, batch_size=8, policy_kwargs=dict(d_model=16, n_heads=2))
    CompassPPO("CompassPolicy", vec_env, tensorboard_log=tmp_path / "runs", **tiny).save(tmp_path / "path.zip")
    assert CompassPPO.load(tmp_path / "path.zip").tensorboard_log == str(tmp_path / "runs")  # stored as text
    CompassPPO("CompassPolicy", vec_env, learning_rate=lambda progress: 1e-3, **tiny).save(tmp_path / "lambda.zip")
    with pytest.raises(ValueError, match=r"data entry 'learning_rate' is not what .* \(trusted=True loads a file"):
        CompassPPO.load(tmp_path / "lambda.zip")
    replaced = {"learning_rate": 1e-3, "lr_schedule": lambda progress: 1e-3}  # SB3's way to skip an entry
    assert CompassPPO.load(tmp_path / "lambda.zip", custom_objects=replaced).learning_rate == 1e-3
    with open(SHIPPED, "rb") as stream:  # a file object is checked as a path is
        assert CompassPPO.load(stream, device="cpu").num_timesteps > 0
    marker = tmp_path / "PWNED"
    with open(crafted(SHIPPED, tmp_path / "crafted.zip", "something_extra", marker), "rb") as stream:
        with pytest.raises(ValueError, match="data entry 'something_extra' holds pickled Python"):
            CompassPPO.load(stream, device="cpu")
    assert not marker.exists()
    with pytest.raises(ValueError, match=r"^load: \['stats_window_size'\] take effect at construction only"):
        CompassPPO.load(tmp_path / "path.zip", stats_window_size=5)
