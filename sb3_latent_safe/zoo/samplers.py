"""
Optuna samplers and converters for ``python -m rl_zoo3.train --algo <ours> --optimize``.

rl_zoo3's objective is the mean *evaluation reward*. Tuning a safety parameter on it would tune safety away
(a barrier weight of 0 often scores best on reward), so the samplers never touch :data:`SAFETY_PARAMETERS`: those
keep the values of the hyperparameter file (or ``-params``). They also leave the compute per env step alone
(``n_steps``, ``batch_size``, ``collect_interval``, ``sequence_batch_size``, ``chunk_length``: tied to ``n_envs``, the
imagined-batch size and the time a trial takes) and nested dicts
(``policy_kwargs``, ``world_model_kwargs``: rl_zoo3 would replace them whole) alone.

A sampler returns constructor arguments (rl_zoo3 passes them to the algorithm); the converter turns the raw
``trial.params`` of a stored study back into the same arguments (``--trial-id`` / ``load_trial``). Each sampler
samples only the arguments its algorithm's constructor accepts, so an algorithm added to
:data:`sb3_latent_safe.algorithms.ALGORITHMS` later gets the sampler of its family without a change here.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

from sb3_latent_safe.zoo.callbacks import set_current_trial

__all__ = ["SAFETY_PARAMETERS", "convert_params", "make_converter", "make_sampler", "sample_params"]

#: never sampled: the barrier (Eq. 9, 12; SWPPO's reward penalty), the cost labels and the CMDP budget/multiplier
SAFETY_PARAMETERS = frozenset(
    {
        "barrier_coef",
        "violation_penalty_coef",
        "eta",
        "alpha",
        "unsafe_threshold",
        "barrier_kwargs",
        "cost_limit",
        "cost_rate_limit",
        "lagrangian_lr",
        "lagrangian_kp",
        "lagrangian_kd",
        "initial_lagrangian",
        "lagrangian_upper_bound",
        "failure_cost_to_go",
        "cost_vf_coef",
    }
)


def _accepted(algorithm: type[BaseAlgorithm]) -> set[str]:
    """Keyword arguments of the constructor, through ``**kwargs`` forwarding to parent classes (as LatentPPO does)."""
    names: set[str] = set()
    for cls in algorithm.__mro__:
        init = cls.__dict__.get("__init__")
        if init is None:
            continue
        params = inspect.signature(init).parameters
        names |= {name for name, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
            break
    return names - {"self", "policy", "env"}


def sample_params(trial: Any, algorithm: type[BaseAlgorithm]) -> dict[str, Any]:
    """
    Raw Optuna parameters for ``algorithm`` (what ``trial.params`` holds afterwards); see :func:`convert_params`.

    :param trial: the Optuna trial
    :param algorithm: the algorithm class
    :return: the sampled raw parameters
    """
    accepted = _accepted(algorithm)
    raw: dict[str, Any] = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.05, log=True),
    }
    if issubclass(algorithm, OnPolicyAlgorithm):
        raw["one_minus_gae_lambda"] = trial.suggest_float("one_minus_gae_lambda", 1e-3, 0.1, log=True)
        raw["ent_coef"] = trial.suggest_float("ent_coef", 1e-6, 3e-2, log=True)
        raw["max_grad_norm"] = trial.suggest_float("max_grad_norm", 0.3, 2.0)
    if "clip_range" in accepted:
        raw["clip_range"] = trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3])
    if "n_epochs" in accepted:
        raw["n_epochs"] = trial.suggest_categorical("n_epochs", [1, 2, 5, 10])
    # The latent family: imagination and world-model data, not the barrier.
    if "imagination_horizon" in accepted:
        raw["imagination_horizon"] = trial.suggest_categorical("imagination_horizon", [5, 10, 15])
    if "policy_update_interval" in accepted:
        # the actor's learning per env step, the lever of benchmarks/results/ablation (with the learning rate); 3 is
        # LatentSWPPO's default
        raw["policy_update_interval"] = trial.suggest_categorical("policy_update_interval", [1, 2, 3, 4])
    if "exploration_noise" in accepted:
        raw["exploration_noise"] = trial.suggest_float("exploration_noise", 0.0, 0.3)
    if "tau" in accepted:
        raw["tau"] = trial.suggest_float("tau", 1e-3, 0.08, log=True)
    return {key: value for key, value in raw.items() if _target(key) in accepted}


def _target(raw_key: str) -> str:
    return raw_key.removeprefix("one_minus_")


def convert_params(raw: dict[str, Any]) -> dict[str, Any]:
    """
    Turn raw parameters (``trial.params``) into constructor arguments: ``one_minus_x`` becomes ``x = 1 - value``.

    :param raw: the raw parameters
    :return: constructor keyword arguments
    """
    converted = {}
    for key, value in raw.items():
        if key.startswith("one_minus_"):
            converted[_target(key)] = 1.0 - value
        else:
            converted[key] = value
    leaked = SAFETY_PARAMETERS & converted.keys()
    if leaked:
        raise ValueError(f"safety parameters {sorted(leaked)} must not be tuned on reward: remove them from the study")
    return converted


def make_sampler(algorithm: type[BaseAlgorithm]) -> Callable[..., dict[str, Any]]:
    """The rl_zoo3 sampler for ``algorithm``: ``sampler(trial, n_actions, n_envs, additional_args) -> kwargs``."""

    def sampler(trial: Any, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
        raw = sample_params(trial, algorithm)
        for key, value in convert_params(raw).items():
            if key not in raw:
                trial.set_user_attr(key, value)  # the true value next to the raw one, as rl_zoo3's samplers do
        set_current_trial(trial)
        return convert_params(raw)

    sampler.__name__ = f"sample_{algorithm.__name__}_params"
    sampler.__qualname__ = sampler.__name__
    return sampler


def make_converter(algorithm: type[BaseAlgorithm]) -> Callable[[dict[str, Any]], dict[str, Any]]:
    """The rl_zoo3 converter for ``algorithm`` (raw ``trial.params`` to constructor arguments)."""

    def converter(params: dict[str, Any]) -> dict[str, Any]:
        return convert_params(params)

    converter.__name__ = f"convert_{algorithm.__name__}_params"
    converter.__qualname__ = converter.__name__
    return converter
