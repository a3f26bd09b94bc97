"""A privileged continuous-action expert built on highway-env's own driver models.

A persistent :class:`highway_env.vehicle.behavior.IDMVehicle` "brain" is
synced to the ego each decision and asked what it would do: MOBIL lane
changes, route following (``follow_road`` along a planned route where the
scenario has one), lane-centring steering (``steering_control``) and IDM
acceleration. Two additions make it a safe demonstrator:

* a collision shield: every other vehicle and the ego are extrapolated at
  constant velocity over ``horizon`` seconds; if the ego would come within a
  car's length of a vehicle in front of it, it brakes. IDM alone only looks
  at the leader in its own lane and drives into crossing traffic;
* a curve speed limit, so that the lane-following controller is not asked to
  take a curve faster than ``max_lateral_acc`` allows.

The expert's actions are normalised to the env's action space. With
``noise_std > 0`` it executes ``clean + noise`` (DART-style demonstrations)
while :meth:`act` still returns the clean label.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from .actions import to_normalised


@dataclass
class ExpertConfig:
    horizon: float = 3.0            # [s] shield look-ahead
    shield_margin: float = 1.5      # [m] clearance added to the vehicles' half lengths
    max_lateral_acc: float = 3.0    # [m/s^2] for the curve speed limit
    cruise_speed: float = 25.0      # [m/s] when the lane has no speed limit
    noise_std: float | tuple[float, float] = 0.0  # executed-action noise std, normalised (acc, steer)
    noise_prob: float = 1.0         # fraction of steps with noise
    lane_changes: bool = True       # MOBIL lane changes; False = lane keeping + IDM car following
    # Lane-following steering gains (highway-env's defaults: TAU_HEADING 0.2, TAU_LATERAL 0.6,
    # TAU_PURSUIT 0.1). At a 5 Hz policy a 0.2 s heading loop is dead-beat: fine for a privileged
    # driver, but a student that estimates its heading from pixels with any error then overshoots
    # every decision and the steering chatters. Slower loops give a label that a camera policy can
    # follow; pursuit_time = heading_time makes the curve feed-forward exact in steady state.
    heading_time: float = 0.2       # [s] heading controller time constant (1 / gain)
    lateral_time: float = 0.6       # [s] lateral-offset controller time constant
    pursuit_time: float = 0.1       # [s] how far ahead the lane heading is read (speed x this)

    def __post_init__(self):
        for name in ("heading_time", "lateral_time", "pursuit_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExpertConfig.{name} = {getattr(self, name)}: expected a time > 0 [s]")


class ExpertDriver:
    """Drive a :class:`~uniada_sim.env.CameraDrivingEnv` with privileged state.

    Example::

        env = gym.make("uniada_sim/highway-v0").unwrapped
        expert = ExpertDriver(env, seed=0)
        obs, info = env.reset(seed=0); expert.reset()
        clean, executed = expert.act()
        env.step(executed)
    """

    def __init__(self, env, config: ExpertConfig | None = None, seed: int | None = None):
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.config = config or ExpertConfig()
        self.rng = np.random.default_rng(seed)
        self.brain: IDMVehicle | None = None

    def reset(self) -> None:
        ego = self.env.ego
        self.brain = IDMVehicle(self.env.road, ego.position.copy(), ego.heading, ego.speed,
                                target_lane_index=ego.lane_index, enable_lane_change=self.config.lane_changes)
        self.brain.lane_index, self.brain.lane = ego.lane_index, ego.lane
        cfg = self.config
        # instance attributes shadow IDMVehicle's class constants that steering_control reads
        self.brain.KP_HEADING, self.brain.KP_LATERAL = 1.0 / cfg.heading_time, 1.0 / cfg.lateral_time
        self.brain.TAU_PURSUIT = cfg.pursuit_time
        dest = getattr(self.env, "destination", None)
        if dest:
            self.brain.plan_route_to(dest)

    # -- pieces ----------------------------------------------------------------
    def _sync(self) -> None:
        ego, b = self.env.ego, self.brain
        b.position = ego.position.copy()
        b.heading, b.speed = ego.heading, ego.speed
        b.lane_index, b.lane = ego.lane_index, ego.lane
        b.crashed = False
        limit = ego.lane.speed_limit or self.config.cruise_speed
        b.target_speed = min(limit, self._curve_speed())
        b.timer += 1.0 / self.env.policy_frequency

    def _curve_speed(self) -> float:
        """Highest speed [m/s] at which the curvature ahead stays under max_lateral_acc."""
        b = self.brain
        lane = self.env.road.network.get_lane(b.target_lane_index)
        s = lane.local_coordinates(b.position)[0]
        worst = 0.0
        for ds in (0.0, 5.0, 10.0, 20.0, 30.0):
            h0, h1 = lane.heading_at(s + ds), lane.heading_at(s + ds + 2.0)
            worst = max(worst, abs(math.remainder(h1 - h0, 2 * math.pi)) / 2.0)
        return math.sqrt(self.config.max_lateral_acc / worst) if worst > 1e-4 else math.inf

    def _shield(self) -> float:
        """Braking [m/s^2] (<= 0) needed to avoid an extrapolated conflict, 0 if none."""
        ego, cfg = self.env.ego, self.config
        p0, v0 = ego.position, ego.velocity
        direction = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        ts = np.linspace(0.0, cfg.horizon, 13)
        worst = 0.0
        for other in self.env.road.vehicles:
            if other is ego:
                continue
            rel = other.position - p0
            if np.dot(rel, rel) > (cfg.horizon * 40.0) ** 2:
                continue
            d = (rel[None, :] + (other.velocity - v0)[None, :] * ts[:, None])
            dist = np.linalg.norm(d, axis=1)
            reach = (ego.LENGTH + other.LENGTH) / 2 + cfg.shield_margin
            hit = np.nonzero(dist < reach)[0]
            if hit.size == 0:
                continue
            t_hit = ts[hit[0]]
            # Only conflicts in front of the ego are its to avoid.
            if np.dot(d[hit[0]], direction) <= 0:
                continue
            # Constant deceleration that stops the ego short of the conflict.
            gap = max(float(np.dot(d[hit[0]], direction)) + ego.speed * t_hit - reach, 0.5)
            need = -(ego.speed ** 2) / (2 * gap) if t_hit > 0 else -10.0
            worst = min(worst, need)
        return worst

    def _junction_yield(self) -> float | None:
        """Acceleration [m/s^2] that holds the ego at the stop line while the junction is busy.

        Only for road networks with junction nodes ("o*" -> "ir*" approaches, as in
        highway-env's intersection). None when the ego may go.
        """
        ego = self.env.ego
        start, end, _ = ego.lane_index
        if not (start.startswith("o") and end.startswith("ir")):
            return None
        lane = ego.lane
        d_stop = lane.length - lane.local_coordinates(ego.position)[0]
        if d_stop > 25.0:
            return None
        # Time to cross the junction (about 25 m past the stop line) accelerating at 3 m/s^2.
        dist, v, a = d_stop + 25.0, max(ego.speed, 0.0), 3.0
        t_clear = (-v + math.sqrt(v * v + 2 * a * dist)) / a + 1.0
        for other in self.env.road.vehicles:
            if other is ego:
                continue
            o_start, o_end, _ = other.lane_index
            if o_start.startswith("ir"):
                busy = True  # inside the junction
            elif o_start.startswith("o") and o_end.startswith("ir") and o_start != start:
                d_other = other.lane.length - other.lane.local_coordinates(other.position)[0]
                busy = d_other / max(other.speed, 0.5) < t_clear and d_other < 60.0
            else:
                busy = False
            if busy:
                if d_stop > 1.0:
                    return -min(ego.speed ** 2 / (2 * (d_stop - 1.0)) + 0.5, 5.0)
                return -5.0 if ego.speed > 0.2 else -1.0
        return None

    # -- API -------------------------------------------------------------------
    def clean_action(self) -> np.ndarray:
        """The expert's action for the current state, normalised to [-1, 1]^2."""
        if self.brain is None:
            raise RuntimeError("ExpertDriver.reset() must be called after env.reset()")
        self._sync()
        road, ego, b = self.env.road, self.env.ego, self.brain
        i = road.vehicles.index(ego)
        road.vehicles[i] = b  # the brain sees the traffic exactly as the ego does
        try:
            b.act()
        finally:
            road.vehicles[i] = ego
        acc = float(b.action["acceleration"])
        shield = self._shield()
        if shield < 0:
            acc = min(acc, shield)
        hold = self._junction_yield()
        if hold is not None:
            acc = min(acc, hold)
        # Braking never reverses the car: at most to a standstill within one decision.
        dt = 1.0 / self.env.policy_frequency
        if acc < 0 and ego.speed + acc * dt < 0:
            acc = -max(ego.speed, 0.0) / dt
        return to_normalised([acc, float(b.action["steering"])],
                             self.env.acceleration_range, self.env.steering_range).astype(np.float32)

    def act(self) -> tuple[np.ndarray, np.ndarray]:
        """(clean label, executed action): equal unless action noise is configured."""
        clean = self.clean_action()
        executed = clean
        cfg = self.config
        std = np.broadcast_to(np.asarray(cfg.noise_std, dtype=np.float64), (2,))
        if std.any() and self.rng.random() < cfg.noise_prob:
            noise = self.rng.normal(0.0, 1.0, size=2) * std
            executed = np.clip(clean + noise, -1.0, 1.0).astype(np.float32)
        return clean, executed
