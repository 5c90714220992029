"""
``import sb3_latent_safe`` registers the gym ids without importing torch or Stable-Baselines3 (issue 16, item 6).

The algorithm classes are loaded on first use by the package's module ``__getattr__``. The import checks run in a
fresh interpreter: in this one, other tests have long since imported torch.
"""

import json
import subprocess
import sys

import pytest

HEAVY_MODULES = ("torch", "stable_baselines3", "rl_zoo3")


def _fresh_python(code: str) -> dict:
    """Run ``code`` in a new interpreter; it prints one JSON object, returned here."""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "make",
    [
        pytest.param("import sb3_latent_safe; env = gym.make('SafeBEV-LaneKeep-v0')", id="import-then-make"),
        # gymnasium's "module:id" form imports the module itself: no import line in the user's code
        pytest.param("env = gym.make('sb3_latent_safe:SafeBEV-LaneKeep-v0')", id="module-colon-id"),
    ],
)
def test_import_and_make_load_neither_torch_nor_sb3(make):
    code = (
        "import json, sys\n"
        "import gymnasium as gym\n"
        f"{make}\n"
        "env.reset(seed=0)\n"
        "env.step(env.action_space.sample())\n"
        "env.close()\n"
        f"print(json.dumps({{'id': env.spec.id, 'loaded': [m for m in {HEAVY_MODULES!r} if m in sys.modules]}}))\n"
    )
    result = _fresh_python(code)
    assert result["id"] == "SafeBEV-LaneKeep-v0"
    assert result["loaded"] == [], f"import sb3_latent_safe + gym.make loaded {result['loaded']}"


def test_every_registered_id_is_there_after_the_light_import():
    code = (
        "import json, sys\n"
        "import gymnasium as gym\n"
        "import sb3_latent_safe\n"
        "ours = sorted(i for i in gym.registry if i.startswith('SafeBEV-'))\n"
        "print(json.dumps({'ours': ours, 'ids': sorted(sb3_latent_safe.envs.ENV_IDS),"
        f" 'loaded': [m for m in {HEAVY_MODULES!r} if m in sys.modules]}}))\n"
    )
    result = _fresh_python(code)
    assert result["ours"] == result["ids"] and result["ids"]
    assert result["loaded"] == []


def test_algorithm_classes_load_on_first_use():
    code = (
        "import json, sys\n"
        "import sb3_latent_safe\n"
        "before = 'torch' in sys.modules\n"
        "listed = sorted(dir(sb3_latent_safe))\n"
        "from sb3_latent_safe import LatentSWPPO\n"
        "print(json.dumps({'before': before, 'after': 'torch' in sys.modules, 'listed': listed,"
        " 'name': LatentSWPPO.__name__}))\n"
    )
    result = _fresh_python(code)
    assert (result["before"], result["after"], result["name"]) == (False, True, "LatentSWPPO")
    assert {"SWPPO", "LatentPPO", "LatentSWPPO", "PPOLagrangian", "RoachPPO", "envs", "__version__"} <= set(result["listed"])


def test_from_import_gives_the_classes_the_algorithm_table_names():
    import sb3_latent_safe
    from sb3_latent_safe import SWPPO, LatentPPO, LatentSWPPO, PPOLagrangian, RoachPPO
    from sb3_latent_safe.algorithms import ALGORITHMS
    from sb3_latent_safe.latent_swppo import LatentSWPPO as DefinedLatentSWPPO

    assert LatentSWPPO is DefinedLatentSWPPO
    assert [ALGORITHMS[name] for name in ("latent_swppo", "latent_ppo", "swppo", "ppo_lagrangian", "roach_ppo")] == [
        LatentSWPPO,
        LatentPPO,
        SWPPO,
        PPOLagrangian,
        RoachPPO,
    ]
    for name in sb3_latent_safe.__all__:
        assert getattr(sb3_latent_safe, name) is not None
        assert name in dir(sb3_latent_safe)


def test_unknown_attribute_raises_attribute_error_naming_it():
    import sb3_latent_safe

    with pytest.raises(AttributeError, match="NoSuchAlgorithm"):
        sb3_latent_safe.NoSuchAlgorithm  # noqa: B018
    with pytest.raises(ImportError, match="NoSuchAlgorithm"):
        from sb3_latent_safe import NoSuchAlgorithm  # noqa: F401
    assert not hasattr(sb3_latent_safe, "no_such_thing")
