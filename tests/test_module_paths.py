"""
The latent-only parts moved to ``sb3_latent_safe.common.latent`` (issue 17); the old module paths stay as shims.

Pickled checkpoints name classes by module path (an SB3 zip pickles ``rollout_buffer_class``), so every old path
must still import and give the very same objects, and a model saved now must name the new paths and load.
"""

import base64
import importlib
import json
import pathlib
import pickle
import zipfile

import numpy as np
import pytest
from helpers import lanekeep, tiny_latent

from sb3_latent_safe.common.latent.imagination_buffer import ImaginationBuffer
from sb3_latent_safe.latent_swppo import LatentSWPPO

DATA = pathlib.Path(__file__).parent / "data"

#: old module path -> new module path
MOVED = {
    "sb3_latent_safe.common.buffers": "sb3_latent_safe.common.latent.sequence_replay_buffer",
    "sb3_latent_safe.common.imagination_buffer": "sb3_latent_safe.common.latent.imagination_buffer",
    "sb3_latent_safe.common.type_aliases": "sb3_latent_safe.common.latent.type_aliases",
    "sb3_latent_safe.common.world_model": "sb3_latent_safe.common.latent.world_model",
    **{
        f"sb3_latent_safe.common.world_model.{name}": f"sb3_latent_safe.common.latent.world_model.{name}"
        for name in ("losses", "metrics", "networks", "rssm", "world_model")
    },
}


@pytest.mark.parametrize("old_path", sorted(MOVED))
def test_old_path_gives_the_same_objects_as_the_new_one(old_path):
    old, new = importlib.import_module(old_path), importlib.import_module(MOVED[old_path])
    assert old is not new and old.__all__ == new.__all__ and new.__all__
    for name in new.__all__:
        assert getattr(old, name) is getattr(new, name), f"{old_path}.{name}"
        # what unpickling a checkpoint that names the old path does (pickle's GLOBAL opcode)
        assert pickle.loads(f"c{old_path}\n{name}\n.".encode()) is getattr(new, name)


def test_checkpoint_naming_the_old_path_loads_with_the_moved_class():
    # saved at d8cb456, before the move: its rollout_buffer_class is pickled as common.imagination_buffer
    with zipfile.ZipFile(DATA / "latent_swppo_d8cb456.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["rollout_buffer_class"]["__module__"] == "sb3_latent_safe.common.imagination_buffer"
    model = LatentSWPPO.load(DATA / "latent_swppo_d8cb456.zip", device="cpu")
    assert model.rollout_buffer_class is ImaginationBuffer


def test_a_model_saved_now_names_the_new_paths_and_loads(tmp_path):
    model = LatentSWPPO("BEVPolicy", lanekeep(), seed=0, **tiny_latent())
    model.learn(128)
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    pickled = base64.b64decode(data["rollout_buffer_class"][":serialized:"])
    assert b"sb3_latent_safe.common.latent.imagination_buffer" in pickled
    assert b"sb3_latent_safe.common.imagination_buffer" not in pickled

    loaded = LatentSWPPO.load(tmp_path / "model.zip", device="cpu")
    assert loaded.rollout_buffer_class is ImaginationBuffer
    env = lanekeep(seed=1)
    obs, state, loaded_state = env.reset(), None, None
    for _ in range(5):
        action, state = model.predict(obs, state=state, deterministic=True)
        loaded_action, loaded_state = loaded.predict(obs, state=loaded_state, deterministic=True)
        np.testing.assert_array_equal(action, loaded_action)
        obs, *_ = env.step(action)
    env.close()
