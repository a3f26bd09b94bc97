"""The expert's settings (:class:`ExpertConfig`), apart from ``expert.py`` so that the training config
and the command line can nest them without importing highway-env."""
from __future__ import annotations

from dataclasses import dataclass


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
    # Curve anticipation. 0 (the default): the speed
    # limit is the tightest curve within 30 m of the current lane segment, extrapolated, so a curve
    # in the next segment is seen only once the ego is on it and the IDM target drops at once -- a
    # braking step a camera student imitates badly. > 0: the road is followed into the next
    # segments up to curve_lookahead and each curve's limit is relaxed by braking at curve_decel,
    # so the teacher slows down early and gently, as the camera sees the curve coming.
    curve_decel: float = 0.0        # [m/s^2] planned braking towards a curve; 0 = react at 30 m
    curve_lookahead: float = 60.0   # [m] how far ahead curves are planned for (with curve_decel > 0)
    # IDM's leader. 0 (default): highway-env's, a vehicle on the ego's current lane segment only, so a
    # slow car a few metres into the next segment is invisible until the ego crosses the (unseen)
    # segment boundary, and the label jumps to -5 m/s^2 there. > 0: the nearest vehicle in the ego's
    # lane along the road ahead, across segments, up to this distance.
    leader_range: float = 0.0       # [m] along-road leader search for IDM; 0 = highway-env's

    def __post_init__(self):
        for name in ("heading_time", "lateral_time", "pursuit_time"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExpertConfig.{name} = {getattr(self, name)}: expected a time > 0 [s]")
        if not self.curve_decel >= 0:
            raise ValueError(f"ExpertConfig.curve_decel = {self.curve_decel}: expected a deceleration >= 0 [m/s^2]"
                             " (0 = no planned braking)")
        if not self.leader_range >= 0:
            raise ValueError(f"ExpertConfig.leader_range = {self.leader_range}: expected a distance >= 0 [m]"
                             " (0 = highway-env's same-segment leader)")
        if not self.curve_lookahead > 0:
            raise ValueError(f"ExpertConfig.curve_lookahead = {self.curve_lookahead}: expected a distance > 0 [m]")
