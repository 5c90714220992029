"""``benchmarks/_probe.py``: what the latent-model probes share (model loading, the env check, the written result)."""

import pytest
from benchmark_scripts import load
from helpers import save_untrained_latent

from sb3_latent_safe.latent_swppo import LatentSWPPO

probe = load("_probe")


@pytest.fixture
def untrained_model(tmp_path):
    path = tmp_path / "model.zip"
    save_untrained_latent(path)
    return path


def test_a_latent_model_loads_on_the_cpu_and_others_are_refused(untrained_model):
    model = probe.load_latent_model("latent_swppo", str(untrained_model))
    assert isinstance(model, LatentSWPPO) and model.device.type == "cpu"
    with pytest.raises(SystemExit, match=r"--algo must be one of .*latent_swppo.*\(a barrier\), got 'ppo'"):
        probe.load_latent_model("ppo", str(untrained_model), needs="a barrier")


def test_the_env_must_give_the_models_frames(untrained_model):
    model = probe.load_latent_model("latent_swppo", str(untrained_model))
    env = probe.make_matching_env(model, "SafeBEV-LaneKeep-v0", {"bev_size": 32}, "unused")
    assert sorted(env.observation_space.shape) == sorted(model.observation_space.shape)
    env.close()
    with pytest.raises(SystemExit, match=r"gives \(48, 48, 3\): pass the size it was trained with"):
        probe.make_matching_env(model, "SafeBEV-LaneKeep-v0", {"bev_size": 48}, "pass the size it was trained with")


def test_the_result_is_printed_and_written_only_when_asked(tmp_path, capsys):
    out = tmp_path / "result.md"
    assert probe.write_result(["# title", "", "| a |"], str(out)) == "# title\n\n| a |\n"
    assert out.read_text() == "# title\n\n| a |\n"
    assert "| a |" in capsys.readouterr().out
    probe.write_result(["# other"], "")
    assert out.read_text() == "# title\n\n| a |\n" and "wrote" not in capsys.readouterr().out
