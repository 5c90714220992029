"""Reference drivers for learnability checks and tests: random, zero-action and a scripted route follower.

The scripted driver reads the simulator state (privileged information no agent gets): it steers onto the
route lane with pure pursuit and follows the reward's desired speed with a proportional speed controller, so
it drives the route carefully. It is the yardstick a learned agent is compared against.
"""

from __future__ import annotations

import numpy as np
from highway_env.utils import wrap_to_pi

from sb3_latent_safe.envs.reward import desired_speed


class ScriptedDriver:
    """Pure-pursuit steering onto the route lane + proportional control to the desired speed.

    :param env: a SafeBEV env (wrapped or not)
    :param lookahead_time: pure-pursuit look-ahead [s] (at least ``min_lookahead`` metres)
    :param speed_margin: drive this much below the desired speed [m/s]
    :param speed_factor: then scale the target speed by this factor: the target is
        ``speed_factor * max(0, desired_speed - speed_margin)`` (below 1: a slower driver, above 1: a faster one)
    """

    def __init__(
        self,
        env,
        lookahead_time: float = 0.6,
        min_lookahead: float = 5.0,
        speed_margin: float = 0.5,
        speed_factor: float = 1.0,
    ) -> None:
        self.env = env
        self.lookahead_time = lookahead_time
        self.min_lookahead = min_lookahead
        self.speed_margin = speed_margin
        self.speed_factor = speed_factor

    def __call__(self, obs: np.ndarray | None = None) -> np.ndarray:
        env = self.env.unwrapped
        env = getattr(env, "current_env", env)  # a ScenarioMix drives its current scenario
        ego = env.vehicle
        state = env._route_state
        route = env.route
        k = state.piece
        piece = route.pieces[k]
        lookahead = max(self.min_lookahead, self.lookahead_time * max(ego.speed, 0.0))
        segment = route.segment_lanes(k)
        wanted = segment.index(piece.lane)
        current = segment.index(state.lane) if state.lane in segment else wanted
        if current != wanted:
            # Change lanes one at a time, and only into a free gap; otherwise keep the current lane.
            neighbour = current + int(np.sign(wanted - current))
            lane = segment[neighbour] if self._lane_is_free(env, segment[neighbour]) else segment[current]
            s, _ = lane.local_coordinates(ego.position)
            target = lane.position(s + lookahead, 0.0)
        else:
            # Target: the route lane's centre a look-ahead distance ahead (into the next pieces if needed).
            lane = piece.lane
            s, _ = lane.local_coordinates(ego.position)
            ahead = s + lookahead
            while ahead > piece.s_end and k + 1 < len(route.pieces):
                ahead -= piece.s_end
                lane = route.continuation(k)  # follow the road into the next segment; change lanes there
                k += 1
                piece = route.pieces[k]
                ahead += piece.s_start
            target = lane.position(min(ahead, lane.length + 10.0), 0.0)
        delta = target - ego.position
        alpha = wrap_to_pi(np.arctan2(delta[1], delta[0]) - ego.heading)
        distance = max(np.linalg.norm(delta), 1e-3)
        # Pure pursuit for the kinematic bicycle: curvature 2 sin(alpha) / distance; steering = atan(L * curvature).
        steering = np.arctan(ego.LENGTH * 2.0 * np.sin(alpha) / distance)
        steering_range = float(env.config["steering_range"])
        steer_action = float(np.clip(steering / steering_range, -1.0, 1.0))

        gap, _ = env._gap_ahead(state)
        limit = state.lane.speed_limit or 20.0
        v_target = self.speed_factor * max(0.0, desired_speed(limit, gap, env._reward_config) - self.speed_margin)
        if (np.isfinite(gap) and gap < env._reward_config.stop_distance + 1.0) or self._conflict_ahead(env):
            v_target = 0.0
        low, high = env.config["acceleration_range"]
        accel = 1.5 * (v_target - ego.speed)
        accel_action = float(np.clip(accel / (high if accel > 0 else -low), -1.0, 1.0))
        return np.array([accel_action, steer_action], dtype=np.float32)


    @staticmethod
    def _conflict_ahead(env, horizon: float = 2.0, radius: float = 4.5) -> bool:
        """Yield: another road user's constant-velocity path comes within ``radius`` of the ego's path ahead."""
        ego = env.vehicle
        heading = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        for other in env.road.vehicles + [o for o in env.road.objects if getattr(o, "is_pedestrian", False)]:
            offset = other.position - ego.position
            if other is ego or other.speed < 1.0 or np.dot(offset, offset) > 40.0**2 or np.dot(offset, heading) < 0:
                continue
            for t in np.linspace(0.25, horizon, 8):
                ego_future = ego.position + ego.velocity * t
                if np.linalg.norm(other.position + other.velocity * t - ego_future) < radius:
                    return True
        return False

    @staticmethod
    def _lane_is_free(env, lane, front: float = 12.0, rear: float = 15.0) -> bool:
        ego = env.vehicle
        s_ego, _ = lane.local_coordinates(ego.position)
        for other in env.road.vehicles + env.road.objects:
            if other is ego:
                continue
            s_other, lateral = lane.local_coordinates(other.position)
            if abs(lateral) < lane.width_at(s_other) / 2 + 1.0 and -rear < s_other - s_ego < front:
                return False
        return True


class ZeroDriver:
    """Always the zero action: keep speed, wheels straight."""

    def __init__(self, env) -> None:
        self.env = env

    def __call__(self, obs: np.ndarray | None = None) -> np.ndarray:
        return np.zeros(2, dtype=np.float32)


class RandomDriver:
    """Uniform random actions from the action space (seeded)."""

    def __init__(self, env, seed: int = 0) -> None:
        self.space = env.action_space
        self.space.seed(seed)

    def __call__(self, obs: np.ndarray | None = None) -> np.ndarray:
        return self.space.sample()


def run_episode(env, driver, seed: int | None = None, max_steps: int = 10_000) -> dict:
    """Drive one episode; return its length, return, cost, route completion and termination reason."""
    obs, info = env.reset(seed=seed)
    total_reward, total_cost, steps = 0.0, 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated) and steps < max_steps:
        obs, reward, terminated, truncated, info = env.step(driver(obs))
        total_reward += float(reward)
        total_cost += float(info["cost"])
        steps += 1
    return {
        "length": steps,
        "return": total_reward,
        "cost": total_cost,
        "route_completion": 100.0 * info["route_progress"],
        "termination_reason": info["termination_reason"] or ("time_limit" if truncated else None),
    }
