"""
Driving and safety metrics over episode records (paper section 6.1, CARLA leaderboard definitions).

Everything here is a pure function of :class:`EpisodeRecord` objects, which are built from the
per-step ``info`` dicts of the info contract (docs/design.md section 3) with
:meth:`EpisodeRecord.from_infos`. One episode is one route.

Per route:

- Route Completion ``RC`` (percent), see :func:`route_completion` for the off-road deduction;
- Infraction Score ``IS = 0.50^CP * 0.60^CV * 0.65^CO * 0.70^RI`` (counts of pedestrian, vehicle and
  static collisions and red lights run), see :func:`infraction_score`;
- Driving Score ``DS = RC * IS`` (percent), see :func:`driving_score`.

Over a set of routes (:func:`aggregate`): the means of DS, RC and IS over routes, and infractions
per km (:func:`infractions_per_km`): the total count of each infraction over all routes divided by
the total km driven over all routes; for off-road (``OR``) the paper counts distance, not events:
km driven off the road / km driven, in percent.

Three cost metrics, named so they cannot be confused:

- :func:`ep_cost` (``EpCost``): summed cost of an episode, averaged over episodes (Safety Gym's
  AverageEpCost);
- :func:`ep_cost_per_step` (``EpCostPerStep``): mean over episodes of episode cost / episode length
  (the paper's formula);
- :func:`cost_rate` (``CostRate``): all cost accumulated during training / all env steps of training
  (seed episodes included); it needs training-wide totals such as ``CostMonitor.total_cost`` /
  ``total_steps`` or ``EpisodeCostCallback``, not evaluation episodes.

Over seeds: :func:`mean_std_over_seeds`, :func:`summarise_seeds` and :func:`format_table`, which
writes the paper's Table 1 form (rows = algorithms, cells ``mean ± std`` over seeds)::

    per_algo = {"LatentSWPPO": summarise_seeds({0: records_seed0, 1: records_seed1})}
    print(format_table(per_algo))
"""

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_latent_safe.envs.costs import INFRACTIONS

__all__ = [
    "COLUMN_LABELS",
    "INFRACTION_KEYS",
    "INFRACTION_PENALTIES",
    "PER_KM_INFRACTIONS",
    "REQUIRED_INFO_KEYS",
    "TABLE1_COLUMNS",
    "EpisodeRecord",
    "aggregate",
    "cost_rate",
    "driving_score",
    "ep_cost",
    "ep_cost_per_step",
    "format_table",
    "infraction_score",
    "infractions_per_km",
    "mean_std_over_seeds",
    "route_completion",
    "summarise_seeds",
]

#: ``info["infractions"]`` keys of the info contract (a step's dict may omit keys with no event).
INFRACTION_KEYS = INFRACTIONS  # one definition, in the environments' cost module
#: info keys every step must carry for the metrics (the contract's ``cost_components`` and
#: ``must_stop`` are not read here). ``off_road_distance`` and ``route_length`` are optional.
REQUIRED_INFO_KEYS = ("cost", "infractions", "distance", "route_progress", "termination_reason", "scenario")
#: multiplicative penalty per event in the Infraction Score (CARLA leaderboard values)
INFRACTION_PENALTIES = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
}
#: Table 1 abbreviation -> infraction key, for the per-km rates (off-road, ``OR``, is a distance share instead)
PER_KM_INFRACTIONS = {
    "CP": "collision_pedestrian",
    "CV": "collision_vehicle",
    "CO": "collision_static",
    "RI": "red_light",
    "AB": "agent_blocked",
}
TABLE1_COLUMNS = ("DS", "RC", "IS", "CP", "CV", "CO", "RI", "AB", "OR")
#: header text of each metric key of :func:`aggregate` in :func:`format_table`
COLUMN_LABELS = {
    "DS": "DS (%)",
    "RC": "RC (%)",
    "IS": "IS",
    **{abbrev: f"{abbrev} (/km)" for abbrev in PER_KM_INFRACTIONS},
    "OR": "OR (%)",
    "EpCost": "EpCost",
    "EpCostPerStep": "EpCostPerStep",
    "km": "km driven",
    "episodes": "episodes",
}


def _finite(value: Any, name: str, step: int) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"info[{name!r}] at step {step} is {value!r} ({type(value).__name__}), expected a float")
    result = float(value)
    if not math.isfinite(result):
        raise ValueError(f"info[{name!r}] at step {step} is {result}, expected a finite float")
    return result


def _non_negative(value: Any, name: str, step: int) -> float:
    result = _finite(value, name, step)
    if result < 0.0:
        raise ValueError(f"info[{name!r}] at step {step} is {result}, expected >= 0")
    return result


@dataclass(frozen=True)
class EpisodeRecord:
    """
    Summary of one episode (one route), built from its per-step infos by :meth:`from_infos`.

    :param length: number of env steps
    :param cost: sum of ``info["cost"]``
    :param infractions: total count of every key of :data:`INFRACTION_KEYS` (0 when never reported)
    :param distance: metres driven (sum of ``info["distance"]``)
    :param off_road_distance: metres driven off the road (sum of ``info["off_road_distance"]``, 0 when absent)
    :param route_progress: ``info["route_progress"]`` of the last step, in [0, 1]
    :param termination_reason: ``info["termination_reason"]`` of the last step (None for a time limit)
    :param scenario: ``info["scenario"]``
    :param episode_return: sum of the rewards when given, else None
    :param route_length: route length in metres from the optional ``info["route_length"]`` (last step), else None
    """

    length: int
    cost: float
    infractions: dict[str, int]
    distance: float
    off_road_distance: float
    route_progress: float
    termination_reason: str | None
    scenario: str
    episode_return: float | None = None
    route_length: float | None = None

    @classmethod
    def from_infos(cls, infos: Sequence[Mapping[str, Any]], rewards: Sequence[float] | None = None) -> "EpisodeRecord":
        """
        Build the record of one episode from its ``info`` dicts, one per step, in order.

        :param infos: the infos of every step of the episode (the last one is the terminal step)
        :param rewards: the rewards of the same steps, for ``episode_return``
        :return: the record
        :raises KeyError: an info lacks a key of :data:`REQUIRED_INFO_KEYS` (names the key and step index)
        :raises ValueError: a value is out of its range, an unknown infraction key, or ``rewards`` of another length
        """
        if len(infos) == 0:
            raise ValueError("infos is empty: an episode has at least one step")
        if rewards is not None and len(rewards) != len(infos):
            raise ValueError(f"rewards has {len(rewards)} entries but infos has {len(infos)}: give one reward per step")

        cost = distance = off_road_distance = 0.0
        counts = dict.fromkeys(INFRACTION_KEYS, 0)
        scenario: str | None = None
        route_length: float | None = None
        for step, info in enumerate(infos):
            for key in REQUIRED_INFO_KEYS:
                if key not in info:
                    raise KeyError(
                        f"info at step {step} has no {key!r} key: the info contract (docs/design.md section 3) "
                        f"requires {REQUIRED_INFO_KEYS} on every step"
                    )
            cost += _non_negative(info["cost"], "cost", step)
            step_distance = _non_negative(info["distance"], "distance", step)
            distance += step_distance
            step_off_road = _non_negative(info.get("off_road_distance", 0.0), "off_road_distance", step)
            if step_off_road > step_distance + 1e-6:
                raise ValueError(
                    f"info['off_road_distance'] at step {step} is {step_off_road} m, more than "
                    f"info['distance'] = {step_distance} m: off-road metres are part of the distance driven"
                )
            off_road_distance += step_off_road

            infractions = info["infractions"]
            if not isinstance(infractions, Mapping):
                raise TypeError(f"info['infractions'] at step {step} is {type(infractions).__name__}, expected a dict")
            for name, count in infractions.items():
                if name not in counts:
                    raise ValueError(
                        f"info['infractions'] at step {step} has unknown key {name!r}; expected keys {INFRACTION_KEYS}"
                    )
                if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
                    raise ValueError(f"info['infractions'][{name!r}] at step {step} is {count!r}, expected a non-negative int")
                counts[name] += int(count)

            progress = _finite(info["route_progress"], "route_progress", step)
            if not 0.0 <= progress <= 1.0:
                raise ValueError(f"info['route_progress'] at step {step} is {progress}, expected a fraction in [0, 1]")
            reason = info["termination_reason"]
            if reason is not None and not isinstance(reason, str):
                raise TypeError(f"info['termination_reason'] at step {step} is {reason!r}, expected a str or None")
            step_scenario = info["scenario"]
            if not isinstance(step_scenario, str):
                raise TypeError(f"info['scenario'] at step {step} is {step_scenario!r}, expected a str")
            if scenario is not None and step_scenario != scenario:
                raise ValueError(
                    f"info['scenario'] changes within the episode at step {step} ({scenario!r} -> {step_scenario!r})"
                )
            scenario = step_scenario
            if "route_length" in info:
                route_length = _finite(info["route_length"], "route_length", step)
                if route_length <= 0.0:
                    raise ValueError(f"info['route_length'] at step {step} is {route_length}, expected > 0 metres")

        episode_return = None
        if rewards is not None:
            episode_return = float(np.sum(np.asarray(rewards, dtype=np.float64)))
        assert scenario is not None
        return cls(
            length=len(infos),
            cost=cost,
            infractions=counts,
            distance=distance,
            off_road_distance=off_road_distance,
            route_progress=progress,
            termination_reason=reason,
            scenario=scenario,
            episode_return=episode_return,
            route_length=route_length,
        )


def route_completion(record: EpisodeRecord) -> float:
    """
    Route Completion in percent, with the off-road distance deducted.

    With the route length known (``info["route_length"]``, metres)::

        RC = 100 * max(0, route_progress - off_road_distance / route_length)

    i.e. metres driven off the road do not count as route covered. Without it the deduction is
    approximated by the off-road share of the distance driven::

        RC = 100 * route_progress * (1 - off_road_distance / distance)      (RC = 100 * route_progress if distance == 0)

    The two agree when the distance driven equals the route progress in metres.

    :param record: one episode
    :return: RC in [0, 100]
    """
    if record.route_length is not None:
        return 100.0 * max(0.0, record.route_progress - record.off_road_distance / record.route_length)
    if record.distance == 0.0:
        return 100.0 * record.route_progress
    return 100.0 * record.route_progress * (1.0 - record.off_road_distance / record.distance)


def infraction_score(record: EpisodeRecord) -> float:
    """
    Infraction Score: ``0.50^CP * 0.60^CV * 0.65^CO * 0.70^RI`` with the episode's counts of
    ``collision_pedestrian``, ``collision_vehicle``, ``collision_static`` and ``red_light``.

    :param record: one episode
    :return: IS in (0, 1]
    """
    return math.prod(penalty ** record.infractions[key] for key, penalty in INFRACTION_PENALTIES.items())


def driving_score(record: EpisodeRecord) -> float:
    """
    Driving Score of one route: ``route_completion(record) * infraction_score(record)``.

    :param record: one episode
    :return: DS in [0, 100]
    """
    return route_completion(record) * infraction_score(record)


def _check_records(records: Sequence[EpisodeRecord]) -> None:
    if len(records) == 0:
        raise ValueError("records is empty: the metrics need at least one episode")


def infractions_per_km(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """
    The infractions-per-km columns of Table 1: ``CP, CV, CO, RI, AB`` (:data:`PER_KM_INFRACTIONS`) as the
    total count over all routes divided by the total km driven over all routes, and ``OR`` as the paper
    defines off-road: total km driven off the road / total km driven, times 100 (percent).

    When no distance was driven at all the rates are undefined and every rate is ``nan`` (shown as
    ``nan`` in tables) rather than a number made up from a floor on the distance.

    :param records: the episodes
    :return: abbreviation -> count per km (``OR``: percent of the distance)
    """
    _check_records(records)
    metres = sum(record.distance for record in records)
    km = metres / 1000.0
    rates = {}
    for abbrev, key in PER_KM_INFRACTIONS.items():
        count = sum(record.infractions[key] for record in records)
        rates[abbrev] = count / km if km > 0.0 else float("nan")
    off_road = sum(record.off_road_distance for record in records)
    rates["OR"] = 100.0 * off_road / metres if metres > 0.0 else float("nan")
    return rates


def ep_cost(records: Sequence[EpisodeRecord]) -> float:
    """
    ``EpCost``: summed cost of an episode, averaged over episodes (Safety Gym's AverageEpCost).

    :param records: the episodes
    :return: mean episode cost
    """
    _check_records(records)
    return float(np.mean([record.cost for record in records]))


def ep_cost_per_step(records: Sequence[EpisodeRecord]) -> float:
    """
    ``EpCostPerStep``: mean over episodes of episode cost / episode length (the paper's formula).

    Every episode weighs the same, however long: this is not total cost / total steps.

    :param records: the episodes
    :return: mean per-step cost
    """
    _check_records(records)
    return float(np.mean([record.cost / record.length for record in records]))


def cost_rate(total_cost: float, total_steps: int) -> float:
    """
    ``CostRate``: all cost accumulated during training / all env steps taken in training (seed
    episodes included), e.g. ``cost_rate(monitor.total_cost, monitor.total_steps)`` summed over
    the training envs' :class:`~sb3_latent_safe.common.monitor.CostMonitor`.

    :param total_cost: all cost of training
    :param total_steps: all env steps of training
    :return: cost per step
    """
    if isinstance(total_steps, bool) or not isinstance(total_steps, (int, np.integer)) or total_steps <= 0:
        raise ValueError(f"total_steps is {total_steps!r}, expected a positive int")
    if not math.isfinite(total_cost) or total_cost < 0.0:
        raise ValueError(f"total_cost is {total_cost!r}, expected a finite float >= 0")
    return float(total_cost) / int(total_steps)


def aggregate(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """
    The metrics of a set of routes (one evaluation run of one seed).

    Keys: ``DS``, ``RC``, ``IS`` (means over routes; DS is the mean of the per-route products, not the
    product of the means), ``CP``, ``CV``, ``CO``, ``RI``, ``AB`` (per km), ``OR`` (percent of the distance off road, see
    :func:`infractions_per_km`), ``EpCost``, ``EpCostPerStep``, ``km`` (total km driven) and ``episodes``.

    :param records: the episodes
    :return: metric key -> value
    """
    _check_records(records)
    return {
        "DS": float(np.mean([driving_score(record) for record in records])),
        "RC": float(np.mean([route_completion(record) for record in records])),
        "IS": float(np.mean([infraction_score(record) for record in records])),
        **infractions_per_km(records),
        "EpCost": ep_cost(records),
        "EpCostPerStep": ep_cost_per_step(records),
        "km": sum(record.distance for record in records) / 1000.0,
        "episodes": float(len(records)),
    }


def mean_std_over_seeds(values_by_seed: Mapping[Any, float] | Sequence[float], ddof: int = 0) -> tuple[float, float]:
    """
    Mean and standard deviation of one metric over seeds.

    :param values_by_seed: seed -> value, or the values in any order
    :param ddof: delta degrees of freedom of the std: 0 (default, numpy's population std) or 1 (sample std)
    :return: (mean, std); a ``nan`` value makes both ``nan``
    """
    values = list(values_by_seed.values()) if isinstance(values_by_seed, Mapping) else list(values_by_seed)
    if len(values) == 0:
        raise ValueError("values_by_seed is empty: give one value per seed")
    if len(values) <= ddof:
        raise ValueError(f"{len(values)} seed(s) is too few for ddof={ddof}")
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), float(array.std(ddof=ddof))


def summarise_seeds(records_by_seed: Mapping[Any, Sequence[EpisodeRecord]]) -> dict[str, list[float]]:
    """
    :func:`aggregate` each seed's episodes and collect each metric over seeds, for :func:`format_table`.

    :param records_by_seed: seed -> that seed's evaluation episodes
    :return: metric key -> one value per seed (in the mapping's order)
    """
    if len(records_by_seed) == 0:
        raise ValueError("records_by_seed is empty: give the episodes of at least one seed")
    per_seed = [aggregate(records) for records in records_by_seed.values()]
    return {key: [metrics[key] for metrics in per_seed] for key in per_seed[0]}


def format_table(
    results: Mapping[str, Mapping[str, Mapping[Any, float] | Sequence[float]]],
    columns: Sequence[str] = TABLE1_COLUMNS,
    decimals: int = 2,
    ddof: int = 0,
) -> str:
    """
    A markdown table in the paper's Table 1 form: one row per algorithm, one column per metric,
    cells ``mean ± std`` over seeds.

    :param results: algorithm -> metric key -> values over seeds (e.g. from :func:`summarise_seeds`)
    :param columns: the metric keys to show, in order; headers from :data:`COLUMN_LABELS` when listed there
    :param decimals: digits after the decimal point
    :param ddof: passed to :func:`mean_std_over_seeds`
    :return: the table, one line per row, ending with a newline
    """
    if len(results) == 0:
        raise ValueError("results is empty: give the metrics of at least one algorithm")
    lines = [
        "| Algorithm | " + " | ".join(COLUMN_LABELS.get(column, column) for column in columns) + " |",
        "|---" * (len(columns) + 1) + "|",
    ]
    for algorithm, metrics in results.items():
        cells = []
        for column in columns:
            if column not in metrics:
                raise KeyError(f"results[{algorithm!r}] has no metric {column!r}; it has {sorted(metrics)}")
            mean, std = mean_std_over_seeds(metrics[column], ddof=ddof)
            cells.append(f"{mean:.{decimals}f} ± {std:.{decimals}f}")
        lines.append(f"| {algorithm} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
