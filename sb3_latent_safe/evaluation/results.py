"""
One CSV schema for evaluation episodes, shared by ``python -m sb3_latent_safe.evaluate`` and ``benchmarks/tables.py``.

One row per evaluated episode: who was evaluated (``algo``, ``label``, ``model``, ``run``), on what (``scenario``,
``eval_seed``, ``episode``, ``reset_seed``), the :class:`~sb3_latent_safe.evaluation.metrics.EpisodeRecord` fields
(one column per infraction key) and, for reading convenience, the episode's ``RC``, ``IS`` and ``DS``. The metric
columns are derived: :func:`read_episodes` rebuilds the records from the raw fields and ignores them, so a table
made from a CSV always uses the metric definitions of the code that reads it.

A *run* is one (model, evaluation seed) pair: Table 1 cells are ``mean ± std`` over runs.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sb3_latent_safe.evaluation.metrics import (
    INFRACTION_KEYS,
    EpisodeRecord,
    driving_score,
    infraction_score,
    route_completion,
)

__all__ = ["EPISODE_COLUMNS", "EpisodeRow", "episode_row", "group_runs", "read_episodes", "write_episodes"]

_ID_COLUMNS = ("algo", "label", "model", "run", "env_id", "scenario", "eval_seed", "episode", "reset_seed")
_RECORD_COLUMNS = (
    "length",
    "episode_return",
    "cost",
    "distance",
    "off_road_distance",
    "route_progress",
    "route_length",
    "termination_reason",
)
#: column order of the per-episode CSV
EPISODE_COLUMNS = (*_ID_COLUMNS, *_RECORD_COLUMNS, *INFRACTION_KEYS, "RC", "IS", "DS")


@dataclass(frozen=True)
class EpisodeRow:
    """
    One evaluated episode as read back from the CSV.

    :param algo: algorithm name (a key of ``sb3_latent_safe.algorithms.ALGORITHMS``)
    :param label: the row name in tables (e.g. ``LatentSWPPO``)
    :param model: path of the evaluated model file
    :param run: ``"<model index>/<eval seed>"``, the unit of the ``± std`` in tables
    :param env_id: the id given to ``gym.make`` (a mix id, or the scenario itself)
    :param scenario: the scenario the episode ran on (``info["scenario"]``)
    :param eval_seed: evaluation seed
    :param episode: episode index within the (run, scenario)
    :param reset_seed: the seed given to the env's reset
    :param record: the episode's record
    """

    algo: str
    label: str
    model: str
    run: str
    env_id: str
    scenario: str
    eval_seed: int
    episode: int
    reset_seed: int
    record: EpisodeRecord

    @property
    def run_key(self) -> str:
        """The run this episode belongs to: its (model, evaluation seed) pair. The ``run`` column numbers the models
        of one evaluation call only, so two calls that append to one CSV can write the same ``run`` value."""
        return f"{self.model}#{self.eval_seed}"


def episode_row(
    record: EpisodeRecord,
    *,
    algo: str,
    label: str,
    model: str,
    run: str,
    env_id: str,
    eval_seed: int,
    episode: int,
    reset_seed: int,
) -> dict[str, Any]:
    """
    The CSV row of one episode (keys :data:`EPISODE_COLUMNS`).

    :param record: the episode
    :return: column -> value
    """
    return {
        "algo": algo,
        "label": label,
        "model": model,
        "run": run,
        "env_id": env_id,
        "scenario": record.scenario,
        "eval_seed": eval_seed,
        "episode": episode,
        "reset_seed": reset_seed,
        "length": record.length,
        "episode_return": "" if record.episode_return is None else repr(record.episode_return),
        "cost": repr(record.cost),
        "distance": repr(record.distance),
        "off_road_distance": repr(record.off_road_distance),
        "route_progress": repr(record.route_progress),
        "route_length": "" if record.route_length is None else repr(record.route_length),
        "termination_reason": record.termination_reason or "",
        **{key: record.infractions[key] for key in INFRACTION_KEYS},
        "RC": round(route_completion(record), 4),
        "IS": round(infraction_score(record), 6),
        "DS": round(driving_score(record), 4),
    }


def write_episodes(path: str, rows: Iterable[Mapping[str, Any]], append: bool = False) -> None:
    """
    Write (or append) episode rows to ``path``, with a header when the file is new or empty.

    :param path: the CSV file
    :param rows: rows from :func:`episode_row`
    :param append: append to an existing file instead of replacing it
    """
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    mode = "a" if append else "w"
    with open(path, mode, newline="") as file:
        writer = csv.DictWriter(file, EPISODE_COLUMNS)
        if file.tell() == 0:
            writer.writeheader()
        for row in rows:
            writer.writerow(row)


def _optional_float(value: str) -> float | None:
    return None if value == "" else float(value)


def read_episodes(paths: str | Sequence[str]) -> list[EpisodeRow]:
    """
    Read the episodes of one or several CSVs written by :func:`write_episodes`.

    :param paths: one path or several
    :return: the episodes, in file order
    :raises ValueError: a file lacks a column of :data:`EPISODE_COLUMNS` (names the file and the columns)
    """
    if isinstance(paths, str):
        paths = [paths]
    episodes = []
    for path in paths:
        with open(path, newline="") as file:
            reader = csv.DictReader(file)
            missing = [column for column in EPISODE_COLUMNS if column not in (reader.fieldnames or ())]
            if missing:
                raise ValueError(f"{path} is not an evaluation CSV: it lacks the columns {missing}")
            for line, row in enumerate(reader, start=2):
                try:
                    record = EpisodeRecord(
                        length=int(row["length"]),
                        cost=float(row["cost"]),
                        infractions={key: int(row[key]) for key in INFRACTION_KEYS},
                        distance=float(row["distance"]),
                        off_road_distance=float(row["off_road_distance"]),
                        route_progress=float(row["route_progress"]),
                        termination_reason=row["termination_reason"] or None,
                        scenario=row["scenario"],
                        episode_return=_optional_float(row["episode_return"]),
                        route_length=_optional_float(row["route_length"]),
                    )
                except ValueError as error:
                    raise ValueError(f"{path}, line {line}: {error}") from None
                if not math.isfinite(record.cost) or record.length <= 0:
                    raise ValueError(f"{path}, line {line}: cost {record.cost} / length {record.length} out of range")
                episodes.append(
                    EpisodeRow(
                        algo=row["algo"],
                        label=row["label"],
                        model=row["model"],
                        run=row["run"],
                        env_id=row["env_id"],
                        scenario=row["scenario"],
                        eval_seed=int(row["eval_seed"]),
                        episode=int(row["episode"]),
                        reset_seed=int(row["reset_seed"]),
                        record=record,
                    )
                )
    return episodes


def group_runs(
    episodes: Iterable[EpisodeRow], scenarios: Iterable[str] | None = None
) -> dict[str, dict[str, list[EpisodeRecord]]]:
    """
    Records grouped by label, then by run (:attr:`EpisodeRow.run_key`), for
    :func:`~sb3_latent_safe.evaluation.metrics.summarise_seeds`.

    :param episodes: rows from :func:`read_episodes`
    :param scenarios: keep only these scenarios (all when None)
    :return: label -> run -> records (in first-seen order)
    """
    keep = None if scenarios is None else set(scenarios)
    grouped: dict[str, dict[str, list[EpisodeRecord]]] = {}
    for row in episodes:
        if keep is not None and row.scenario not in keep:
            continue
        grouped.setdefault(row.label, {}).setdefault(row.run_key, []).append(row.record)
    return grouped
