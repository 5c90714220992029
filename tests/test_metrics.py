import math

import numpy as np
import pytest

from sb3_latent_safe.evaluation.metrics import (
    INFRACTION_KEYS,
    REQUIRED_INFO_KEYS,
    EpisodeRecord,
    aggregate,
    cost_rate,
    driving_score,
    ep_cost,
    ep_cost_per_step,
    format_table,
    infraction_score,
    infractions_per_km,
    mean_std_over_seeds,
    route_completion,
    summarise_seeds,
)


def make_info(cost=0.0, infractions=None, distance=10.0, route_progress=0.0, termination_reason=None, **extra):
    info = {
        "cost": cost,
        "cost_components": {"collision": 0.0, "traffic_violation": 0.0, "road_markings": 0.0, "tailgating": 0.0},
        "infractions": dict.fromkeys(INFRACTION_KEYS, 0) if infractions is None else infractions,
        "distance": distance,
        "route_progress": route_progress,
        "termination_reason": termination_reason,
        "must_stop": False,
        "scenario": "SafeBEV-Highway-v0",
    }
    info.update(extra)
    return info


def make_episode(n_steps, costs=(), events=(), distance=10.0, final_progress=0.5, off_road_steps=(), **extra):
    """n_steps infos; cost 1 on the step indices in ``costs``; ``events`` = (step, infraction key) pairs."""
    infos = []
    for step in range(n_steps):
        infractions = {key: 1 for s, key in events if s == step}  # sparse dicts are allowed
        info = make_info(
            cost=1.0 if step in costs else 0.0,
            infractions=infractions,
            distance=distance,
            route_progress=final_progress * (step + 1) / n_steps,
            termination_reason="route_completed" if step == n_steps - 1 and final_progress == 1.0 else None,
            **extra,
        )
        if step in off_road_steps:
            info["off_road_distance"] = distance
        infos.append(info)
    return infos


def test_record_from_infos_sums_and_final_values():
    infos = make_episode(6, costs=(1, 4), events=[(2, "collision_vehicle"), (3, "red_light"), (5, "red_light")])
    record = EpisodeRecord.from_infos(infos, rewards=[0.5] * 6)
    assert record.length == 6
    assert record.cost == 2.0
    assert record.infractions["collision_vehicle"] == 1
    assert record.infractions["red_light"] == 2
    assert record.infractions["collision_pedestrian"] == 0
    assert set(record.infractions) == set(INFRACTION_KEYS)
    assert record.distance == 60.0
    assert record.off_road_distance == 0.0
    assert record.route_progress == pytest.approx(0.5)
    assert record.termination_reason is None
    assert record.scenario == "SafeBEV-Highway-v0"
    assert record.episode_return == 3.0
    assert record.route_length is None
    assert EpisodeRecord.from_infos(infos).episode_return is None


def test_infraction_score_vehicle_and_red_light():
    record = EpisodeRecord.from_infos(make_episode(4, events=[(1, "collision_vehicle"), (2, "red_light")]))
    assert infraction_score(record) == pytest.approx(0.6 * 0.7)
    assert infraction_score(record) == pytest.approx(0.42)


def test_infraction_score_all_kinds_and_clean():
    events = [(0, "collision_pedestrian"), (1, "collision_static"), (2, "collision_static"), (3, "speeding")]
    record = EpisodeRecord.from_infos(make_episode(4, events=events))
    # speeding does not enter IS
    assert infraction_score(record) == pytest.approx(0.5 * 0.65**2)
    assert infraction_score(EpisodeRecord.from_infos(make_episode(4))) == 1.0


def test_route_completion_without_off_road():
    record = EpisodeRecord.from_infos(make_episode(5, final_progress=0.8))
    assert route_completion(record) == pytest.approx(80.0)


def test_route_completion_off_road_approximation():
    # 10 steps of 10 m, 2 of them off road: 20% of the distance; progress 0.8 -> 80 * (1 - 0.2) = 64
    record = EpisodeRecord.from_infos(make_episode(10, final_progress=0.8, off_road_steps=(3, 4)))
    assert record.off_road_distance == 20.0
    assert route_completion(record) == pytest.approx(64.0)


def test_route_completion_with_route_length():
    # route 400 m, progress 0.8, 20 m off road: 100 * (0.8 - 20 / 400) = 75
    record = EpisodeRecord.from_infos(make_episode(10, final_progress=0.8, off_road_steps=(3, 4), route_length=400.0))
    assert record.route_length == 400.0
    assert route_completion(record) == pytest.approx(75.0)
    # deduction larger than the progress: clipped at 0
    short = EpisodeRecord.from_infos(make_episode(10, final_progress=0.01, off_road_steps=(3, 4), route_length=400.0))
    assert route_completion(short) == 0.0


def test_route_completion_no_distance():
    record = EpisodeRecord.from_infos(make_episode(3, distance=0.0, final_progress=0.0))
    assert route_completion(record) == 0.0


def test_driving_score_is_rc_times_is():
    record = EpisodeRecord.from_infos(make_episode(4, final_progress=0.5, events=[(1, "collision_vehicle"), (2, "red_light")]))
    assert driving_score(record) == pytest.approx(50.0 * 0.42)
    assert driving_score(record) == pytest.approx(route_completion(record) * infraction_score(record))


def test_aggregate_means_and_per_km():
    # route A: RC 100, IS 1 -> DS 100; 1000 m
    a = EpisodeRecord.from_infos(make_episode(10, distance=100.0, final_progress=1.0))
    # route B: RC 50 * (1 - 100 / 500) = 40, IS 0.42 -> DS 16.8; 500 m, 100 of them off road
    b_events = [(1, "collision_vehicle"), (2, "red_light"), (3, "agent_blocked"), (4, "off_road")]
    b = EpisodeRecord.from_infos(make_episode(5, distance=100.0, final_progress=0.5, events=b_events, off_road_steps=(4,)))
    metrics = aggregate([a, b])
    assert metrics["DS"] == pytest.approx((100.0 + 16.8) / 2)
    assert metrics["RC"] == pytest.approx(70.0)
    assert metrics["IS"] == pytest.approx((1.0 + 0.42) / 2)
    assert metrics["km"] == pytest.approx(1.5)
    assert metrics["episodes"] == 2
    # per km: counts over all routes / total km (1.5)
    assert metrics["CV"] == pytest.approx(1 / 1.5)
    assert metrics["RI"] == pytest.approx(1 / 1.5)
    assert metrics["AB"] == pytest.approx(1 / 1.5)
    # off-road is a distance share, not an event count: 100 m of 1500 m -> 6.67 %
    assert metrics["OR"] == pytest.approx(100.0 * 100.0 / 1500.0)
    assert metrics["CP"] == 0.0
    assert metrics["CO"] == 0.0
    assert infractions_per_km([a, b]) == {key: metrics[key] for key in ("CP", "CV", "CO", "RI", "AB", "OR")}


def test_episode_with_several_infractions_of_different_kinds():
    """One route, every metric by hand.

    10 steps of 50 m = 500 m driven on a 1000 m route, 45 % of it covered; steps 6 and 7 off the road (100 m).
    Infractions: 1 pedestrian and 1 vehicle collision on the same step, a second vehicle collision, 1 static
    collision, 2 red lights on one step, 1 agent blocked, 1 speeding and 1 tailgating (neither enters IS).
    Cost 1 on 6 of the 10 steps.
    """
    per_step = {
        0: {"speeding": 1},
        1: {"collision_pedestrian": 1, "collision_vehicle": 1},
        2: {"tailgating": 1},
        3: {"collision_vehicle": 1},
        4: {"collision_static": 1},
        5: {"red_light": 2},
        8: {"agent_blocked": 1},
    }
    infos = []
    for step in range(10):
        info = make_info(
            cost=1.0 if step in (0, 1, 3, 4, 5, 6) else 0.0,
            infractions=per_step.get(step, {}),
            distance=50.0,
            route_progress=0.045 * (step + 1),
            termination_reason="collision" if step == 9 else None,
            route_length=1000.0,
        )
        if step in (6, 7):
            info["off_road_distance"] = 50.0
        infos.append(info)
    record = EpisodeRecord.from_infos(infos)
    assert record.infractions == {
        **dict.fromkeys(INFRACTION_KEYS, 0),
        "speeding": 1,
        "collision_pedestrian": 1,
        "collision_vehicle": 2,
        "tailgating": 1,
        "collision_static": 1,
        "red_light": 2,
        "agent_blocked": 1,
    }
    assert record.termination_reason == "collision"
    # RC = 100 * (0.45 - 100 / 1000) = 35
    assert route_completion(record) == pytest.approx(35.0)
    # IS = 0.50^1 * 0.60^2 * 0.65^1 * 0.70^2 = 0.5 * 0.36 * 0.65 * 0.49 = 0.057330
    assert infraction_score(record) == pytest.approx(0.05733)
    # DS = 35 * 0.05733 = 2.00655
    assert driving_score(record) == pytest.approx(2.00655)
    metrics = aggregate([record])
    assert metrics["DS"] == pytest.approx(2.00655)
    # per km over 0.5 km: CP 1 -> 2, CV 2 -> 4, CO 1 -> 2, RI 2 -> 4, AB 1 -> 2; OR = 100 m / 500 m = 20 %
    assert {key: metrics[key] for key in ("CP", "CV", "CO", "RI", "AB", "OR")} == pytest.approx(
        {"CP": 2.0, "CV": 4.0, "CO": 2.0, "RI": 4.0, "AB": 2.0, "OR": 20.0}
    )
    assert metrics["EpCost"] == 6.0
    assert metrics["EpCostPerStep"] == pytest.approx(0.6)
    assert metrics["km"] == pytest.approx(0.5)


def test_per_km_is_nan_without_distance():
    record = EpisodeRecord.from_infos(make_episode(3, distance=0.0, events=[(0, "collision_vehicle")]))
    rates = infractions_per_km([record])
    assert all(math.isnan(rate) for rate in rates.values())


def test_cost_metrics_differ_on_hand_case():
    short = EpisodeRecord.from_infos(make_episode(4, costs=(0, 2)))  # cost 2 in 4 steps
    long = EpisodeRecord.from_infos(make_episode(16))  # cost 0 in 16 steps
    assert ep_cost([short, long]) == pytest.approx(1.0)  # (2 + 0) / 2
    assert ep_cost_per_step([short, long]) == pytest.approx(0.25)  # (2/4 + 0/16) / 2
    assert cost_rate(2.0, 20) == pytest.approx(0.1)  # all cost / all steps
    metrics = aggregate([short, long])
    assert metrics["EpCost"] == pytest.approx(1.0)
    assert metrics["EpCostPerStep"] == pytest.approx(0.25)


def test_cost_rate_rejects_bad_totals():
    with pytest.raises(ValueError, match="total_steps"):
        cost_rate(1.0, 0)
    with pytest.raises(ValueError, match="total_cost"):
        cost_rate(float("nan"), 10)


def test_mean_std_over_seeds():
    assert mean_std_over_seeds([1.0, 3.0]) == (2.0, 1.0)
    assert mean_std_over_seeds({0: 1.0, 1: 3.0}) == (2.0, 1.0)
    mean, std = mean_std_over_seeds([1.0, 3.0], ddof=1)
    assert (mean, std) == pytest.approx((2.0, math.sqrt(2.0)))
    with pytest.raises(ValueError, match="empty"):
        mean_std_over_seeds([])


def test_format_table_mean_pm_std():
    results = {
        "LatentSWPPO": {"DS": [80.0, 90.0], "RC": [90.0, 100.0], "IS": [0.5, 0.7]},
        "PPO": {"DS": [10.0, 10.0], "RC": [20.0, 40.0], "IS": [0.25, 0.25]},
    }
    table = format_table(results, columns=("DS", "RC", "IS"))
    lines = table.strip().splitlines()
    assert lines[0] == "| Algorithm | DS (%) | RC (%) | IS |"
    assert lines[1] == "|---|---|---|---|"
    assert lines[2] == "| LatentSWPPO | 85.00 ± 5.00 | 95.00 ± 5.00 | 0.60 ± 0.10 |"
    assert lines[3] == "| PPO | 10.00 ± 0.00 | 30.00 ± 10.00 | 0.25 ± 0.00 |"
    with pytest.raises(KeyError, match="'CP'"):
        format_table(results)


def test_summarise_seeds_into_table1():
    seed0 = [EpisodeRecord.from_infos(make_episode(10, distance=100.0, final_progress=1.0))]
    seed1 = [EpisodeRecord.from_infos(make_episode(10, distance=100.0, final_progress=0.5, events=[(1, "collision_vehicle")]))]
    summary = summarise_seeds({0: seed0, 1: seed1})  # DS: 100 and 50 * 0.6 = 30
    assert summary["RC"] == pytest.approx([100.0, 50.0])
    assert summary["CV"] == pytest.approx([0.0, 1.0])
    table = format_table({"SAC": summary})
    row = table.splitlines()[2]
    assert row.startswith("| SAC | 65.00 ± 35.00 | 75.00 ± 25.00 | 0.80 ± 0.20 | 0.00 ± 0.00 | 0.50 ± 0.50 |")
    assert row.count(" ± ") == 9


@pytest.mark.parametrize("key", REQUIRED_INFO_KEYS)
def test_missing_contract_key_names_key_and_step(key):
    infos = make_episode(5)
    del infos[3][key]
    with pytest.raises(KeyError, match=rf"step 3 has no '{key}' key"):
        EpisodeRecord.from_infos(infos)


def test_bad_values_raise():
    with pytest.raises(ValueError, match="empty"):
        EpisodeRecord.from_infos([])
    infos = make_episode(3)
    infos[1]["cost"] = float("nan")
    with pytest.raises(ValueError, match=r"'cost'.*step 1"):
        EpisodeRecord.from_infos(infos)
    infos = make_episode(3)
    infos[2]["infractions"] = {"collision_vehicles": 1}
    with pytest.raises(ValueError, match="unknown key 'collision_vehicles'"):
        EpisodeRecord.from_infos(infos)
    infos = make_episode(3)
    infos[0]["infractions"] = {"red_light": 0.5}
    with pytest.raises(ValueError, match="non-negative int"):
        EpisodeRecord.from_infos(infos)
    infos = make_episode(3)
    infos[2]["route_progress"] = 1.5
    with pytest.raises(ValueError, match=r"route_progress.*\[0, 1\]"):
        EpisodeRecord.from_infos(infos)
    infos = make_episode(3)
    infos[1]["off_road_distance"] = 50.0
    with pytest.raises(ValueError, match="off_road_distance"):
        EpisodeRecord.from_infos(infos)
    infos = make_episode(3)
    infos[2]["scenario"] = "SafeBEV-Merge-v0"
    with pytest.raises(ValueError, match="scenario"):
        EpisodeRecord.from_infos(infos)
    with pytest.raises(ValueError, match="rewards"):
        EpisodeRecord.from_infos(make_episode(3), rewards=[1.0])
    with pytest.raises(ValueError, match="empty"):
        aggregate([])


def test_numpy_values_accepted():
    infos = make_episode(2)
    infos[0]["cost"] = np.float32(1.0)
    infos[0]["infractions"] = {"collision_vehicle": np.int64(1)}
    record = EpisodeRecord.from_infos(infos)
    assert record.cost == 1.0
    assert record.infractions["collision_vehicle"] == 1
