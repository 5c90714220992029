"""The paper's driving reward (section 5.4), as pure functions of the ego's situation.

``R_total = w_speed * R_speed + w_position * R_position + w_rotation * R_rotation - c * stationary``

- ``R_speed = 1 / (1 + alpha * |v - v_desired|)`` (equal to 1 when ``v == v_desired``), where ``v`` is the
  ego velocity projected on the route lane's direction, so spinning or driving backwards never pays.
- ``R_position = -min(d_lane / D_max, 1)``: 0 at the lane centre, -1 at ``D_max`` (beyond it the episode ends).
- ``R_rotation = 1 / (1 + beta * |heading error|)``.
- ``stationary = 1`` when ``v < v_min`` (signed: reversing counts) and the ego is not stopped for a reason
  (see below), else 0.

Desired speed (Fig. 5a): ``v_desired = min(ratio * speed_limit, max(0, (gap - stop_distance) / headway))``,
where ``gap`` is the bumper-to-bumper distance to the nearest obstacle ahead in the ego's lane (vehicle,
pedestrian, static object) or to a red/yellow light's stop line, and ``headway`` is the target time headway. It
falls linearly to 0 as the ego closes on an obstacle, and recovers when the obstacle moves away: parking behind
a slow car therefore loses the speed term, and the stall rule ends the episode.

"Stopped for a reason": an obstacle or a red/yellow stop line is within ``stop_reason_distance`` metres ahead.
On collision, red-light running, leaving the route (``d_lane > D_max``) and unexplained stalling, the step's
reward is ``failure_reward`` (-1) and the episode terminates.

Deviation from the paper: the route-completion term (``completion_bonus``, on by default; env config key
``reward_completion_bonus``). Every per-step term is positive while the ego is centred and aligned (at most
``w_speed + w_rotation`` per step, since ``R_position <= 0``), and the episode ends when the route is completed,
so the paper's reward pays dawdling: a slower driver collects more steps of positive reward. Measured with the
scripted driver at a fraction of its target speed (``python benchmarks/reward_incentive.py``, seeds 0-2, results in
``benchmarks/results/reward_incentive.md``): on LaneKeep the paper's return is 255.1 at the usual target (route
completed in 140 steps), 295.2 at 0.7 of it and 277.7 at 0.5 (time limit, route not completed); on 6 of the 9
scenarios (Exit, Highway, LaneKeep, Merge, Racetrack, Roundabout) a slower driver earns more than the usual one.
The fix: on the step that completes the route, add ``remaining_steps * (w_speed + w_rotation)``, where
``remaining_steps`` is the number of steps left before the time limit (``duration * policy_frequency`` minus the
steps taken). Finishing early is then worth what the remaining steps could at best have earned: every episode's
return is ``N * (w_speed + w_rotation)`` (``N`` the steps of the time limit) minus each step's shortfall from that
maximum, a step after a failure falling fully short, so the optimum is the route driven centred, aligned and at
the desired speed. Measured the same way: on LaneKeep 375.1 at the usual target, 387.9 exactly at the desired
speed, 302.5 at 0.7; no slower driver out-earns the usual one on any scenario.
The term pays the remaining steps undiscounted, on one step. A learner that discounts at ``gamma < 1`` values
those steps at less than that if it drove them, so finishing early is overpaid, the more so the earlier, and
speeding pays: ``python benchmarks/reward_incentive.py --speed-factors 0.9,1.0,1.1,1.2,1.3,1.5`` (results in
``benchmarks/results/reward_incentive_fast.md``) gives the LaneKeep scripted driver at 1.5 x its target speed
(speeding on 92 steps per episode) a discounted (0.99) return of 171.0, above the same driver's 167.6 at its
usual target. ``completion_discount`` (env config key ``reward_completion_discount``) discounts the remaining
steps as the learner would: the term is ``(w_speed + w_rotation) * sum_{i=1..k} discount**i`` for ``k``
remaining steps, so the *discounted* return of every episode is the discounted maximum minus each step's
discounted shortfall. It defaults to 1 (the undiscounted term above); set it to the learner's ``gamma``.
``info["reward_terms"]["completion"]`` carries the term (0 on every other step). ``completion_bonus=False``
(``config={"reward_completion_bonus": False}``) gives the paper's pure form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    w_speed: float = 1.0
    w_position: float = 1.0
    w_rotation: float = 1.0
    stationary_penalty: float = 1.0  # c
    speed_alpha: float = 0.2  # [1/(m/s)]
    rotation_beta: float = 2.0  # [1/rad]
    d_max: float = 2.0  # [m]
    v_min: float = 1.0  # [m/s], below this the ego is stationary
    desired_speed_ratio: float = 0.9  # of the lane speed limit
    stop_distance: float = 4.0  # [m] gap at which the desired speed reaches 0
    headway: float = 1.5  # [s] target time headway behind an obstacle
    stop_reason_distance: float = 10.0  # [m]
    failure_reward: float = -1.0
    # Not in the paper: on the step that completes the route, add the remaining steps at the per-step maximum.
    completion_bonus: bool = True
    # The discount of the remaining steps in the completion term: 1 pays them undiscounted; the learner's gamma makes
    # finishing early worth exactly what driving those steps at the maximum would be worth to it.
    completion_discount: float = 1.0


def desired_speed(speed_limit: float, gap: float, config: RewardConfig) -> float:
    """Desired speed given the lane speed limit and the gap [m] to the nearest obstacle ahead (inf if none)."""
    cruise = config.desired_speed_ratio * speed_limit
    if not np.isfinite(gap):
        return cruise
    return float(min(cruise, max(0.0, (gap - config.stop_distance) / config.headway)))


def max_step_reward(config: RewardConfig) -> float:
    """The largest per-step reward: speed and rotation terms at 1, position at 0 (lane centre), not stationary."""
    return config.w_speed + config.w_rotation


def completion_reward(remaining_steps: int, config: RewardConfig) -> float:
    """
    Route-completion term (not in the paper): ``remaining_steps`` at the per-step maximum, each discounted by
    ``completion_discount`` per step after the completing one (1: undiscounted), or 0 when off.
    """
    if not config.completion_bonus:
        return 0.0
    steps, discount = max(0, remaining_steps), config.completion_discount
    if discount == 1.0:
        return float(steps * max_step_reward(config))
    return float(max_step_reward(config) * discount * (1.0 - discount**steps) / (1.0 - discount))


def driving_reward(
    speed_along: float,
    v_desired: float,
    d_lane: float,
    heading_error: float,
    stopped_for_reason: bool,
    config: RewardConfig,
) -> tuple[float, dict[str, float]]:
    """Reward of one step and its terms (before any failure override and the route-completion term)."""
    r_speed = 1.0 / (1.0 + config.speed_alpha * abs(speed_along - v_desired))
    r_position = -min(d_lane / config.d_max, 1.0)
    r_rotation = 1.0 / (1.0 + config.rotation_beta * abs(heading_error))
    # Signed speed, as in the paper (R_stationary = 0 only if v > v_min): reversing is penalised like standing.
    stationary = float(speed_along < config.v_min and not stopped_for_reason)
    total = (
        config.w_speed * r_speed
        + config.w_position * r_position
        + config.w_rotation * r_rotation
        - config.stationary_penalty * stationary
    )
    terms = {"speed": r_speed, "position": r_position, "rotation": r_rotation, "stationary": stationary, "completion": 0.0}
    return float(total), terms
