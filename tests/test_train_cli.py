"""The main job's command line (``python -m sb3_latent_safe.train``) refuses bad input before it builds anything."""

import pytest

from sb3_latent_safe.train import main


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "Foo-v0"], "--env: Unknown SafeBEV scenario id 'Foo-v0'"),
        (["--timesteps", "0"], "--timesteps must be positive, got 0"),
        (["--threads", "-1"], "--threads must be positive, got -1"),
        (["--eval-episodes", "0"], "--eval-episodes must be positive, got 0"),
    ],
)
def test_bad_arguments_exit_with_a_usage_error_naming_them(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--log-dir", str(tmp_path)])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert message in error
    if "--env" in argv:
        assert "SafeBEV-LaneKeep-v0" in error  # the known ids are listed
    assert not list(tmp_path.iterdir())  # nothing was built or written


@pytest.mark.usefixtures("one_thread")  # main() sets torch's threads; the fixture gives the session's back
def test_a_mix_id_is_accepted(tmp_path, monkeypatch):
    built = []

    def stop_at_build(algo, env_id, *args):
        built.append((algo, env_id))
        raise RuntimeError("stop before training")

    monkeypatch.setattr("sb3_latent_safe.train.build_model", stop_at_build)
    with pytest.raises(RuntimeError, match="stop before training"):
        main(["--env", "SafeBEV-TrainMix-v0", "--log-dir", str(tmp_path)])
    assert built == [("latent_swppo", "SafeBEV-TrainMix-v0")]
