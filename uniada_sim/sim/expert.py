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

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from uniada_sim.sim.actions import to_normalised
from uniada_sim.sim.expert_config import ExpertConfig  # noqa: F401  (the expert's settings, light to import)



class ExpertDriver:
    """Drive a :class:`~uniada_sim.sim.env.CameraDrivingEnv` with privileged state.

    >>> import gymnasium as gym, uniada_sim
    >>> env = gym.make("uniada_sim/highway-v0").unwrapped
    >>> expert = ExpertDriver(env, seed=0)
    >>> obs, info = env.reset(seed=0); expert.reset()
    >>> clean, executed = expert.act()           # normalised (acceleration, steering)
    >>> clean.shape, bool(abs(clean).max() <= 1), bool((clean == executed).all())   # no noise: executed = label
    ((2,), True, True)
    >>> _ = env.step(executed)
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
        """Highest speed [m/s] at which the curvature ahead stays under max_lateral_acc.

        With ``curve_decel`` > 0 the look-ahead follows the road into the next lanes (the
        default reads only the current lane, extrapolated), and a curve ``ds`` metres ahead
        that allows ``v_c`` allows ``sqrt(v_c^2 + 2 curve_decel ds)`` here: the speed from
        which braking at curve_decel reaches v_c at the curve.
        """
        b, cfg = self.brain, self.config
        if cfg.curve_decel > 0:
            ds = np.arange(0.0, cfg.curve_lookahead + 1e-9, 2.5)
            h0, h1 = np.split(self._headings_ahead(np.concatenate([ds, ds + 2.0])), 2)
        else:
            lane = self.env.road.network.get_lane(b.target_lane_index)
            s = lane.local_coordinates(b.position)[0]
            ds = np.array([0.0, 5.0, 10.0, 20.0, 30.0])
            h0 = np.array([lane.heading_at(s + d) for d in ds])
            h1 = np.array([lane.heading_at(s + d + 2.0) for d in ds])
        curv = np.abs(np.remainder(h1 - h0 + math.pi, 2 * math.pi) - math.pi) / 2.0
        v_curve = np.full(ds.shape, math.inf)
        bent = curv > 1e-4
        v_curve[bent] = np.sqrt(cfg.max_lateral_acc / curv[bent])
        if cfg.curve_decel > 0:
            v_curve = np.sqrt(v_curve ** 2 + 2.0 * cfg.curve_decel * ds)
        return float(v_curve.min())

    def _lanes_ahead(self, reach: float):
        """(lane, start) along the road from the brain's target lane, until ``reach`` [m] is covered.

        ``start`` [m] is the along-road distance from the ego to the lane's origin (<= 0 for the
        first lane). The walk follows highway-env's own next-lane rule (route, else same lane id).
        """
        b, network = self.brain, self.env.road.network
        index = b.target_lane_index
        lane = network.get_lane(index)
        start = -lane.local_coordinates(b.position)[0]
        route = list(b.route) if b.route else None  # next_lane pops from the route it is given
        for _ in range(16):  # lanes are tens of metres long; a bound, not a search depth
            yield lane, start
            start += lane.length
            nxt = network.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
            if start > reach or nxt == index:
                return
            index, lane = nxt, network.get_lane(nxt)

    def _headings_ahead(self, ds: np.ndarray) -> np.ndarray:
        """Lane heading [rad] at each distance ``ds`` [m] ahead along the road (any order)."""
        lanes = list(self._lanes_ahead(float(np.max(ds))))
        starts = np.array([start for _, start in lanes])
        which = np.clip(np.searchsorted(starts, ds, side="right") - 1, 0, len(lanes) - 1)
        return np.array([lanes[k][0].heading_at(d - lanes[k][1]) for k, d in zip(which, ds)])

    def _leader(self):
        """(vehicle, along-road centre distance [m]) of the nearest vehicle ahead in the ego's lane
        within ``leader_range``, or (None, inf)."""
        ego = self.env.ego
        best, best_d = None, math.inf
        for lane, start in self._lanes_ahead(self.config.leader_range):
            for v in self.env.road.vehicles:
                if v is ego:
                    continue
                s_v, lat_v = lane.local_coordinates(v.position)
                if not lane.on_lane(v.position, s_v, lat_v, margin=1):
                    continue
                d = start + s_v
                if 0 < d < min(best_d, self.config.leader_range + 1e-9):
                    best, best_d = v, d
        return best, best_d

    def _idm_along_road(self) -> float:
        """IDM acceleration [m/s^2] of the brain with the along-road leader (highway-env's formula)."""
        b, ego = self.brain, self.env.ego
        v0 = b.target_speed
        if ego.lane is not None and ego.lane.speed_limit is not None:
            v0 = min(v0, ego.lane.speed_limit)
        acc = b.COMFORT_ACC_MAX * (1 - (max(ego.speed, 0.0) / max(abs(v0), 1e-2)) ** b.DELTA)
        leader, d = self._leader()
        if leader is not None:
            acc -= b.COMFORT_ACC_MAX * (b.desired_gap(ego, leader) / max(d, 1e-2)) ** 2
        return float(np.clip(acc, -b.ACC_MAX, b.ACC_MAX))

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
        acc = float(b.action["acceleration"]) if self.config.leader_range <= 0 else self._idm_along_road()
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
