"""The scenario families: one encounter each where what happens next decides the outcome.

Each family places its actors in the road frame of ``envs.scenarios.scenario`` (``along`` in the
ego's direction from the intersection centre, ``lat`` to its right; the approach road runs from
along -70 to -10, the stop line is at -15.5, the near crosswalk at -12, the far one at +12, lanes
are 3.5 m wide, the sidewalk walking line is 8.5 m from the road centre). ``difficulty`` in [0, 1]
moves the trigger later (the nominal ego closer) or the actors faster. Every actor runs on a
fixed clock set from a nominal ego's arrival (``envs.scenarios.actors``); which future is not a
straight line (what constant velocity cannot see coming) is said per family.
"""

from __future__ import annotations

import numpy as np

from envs.scenarios.actors import Program, go_time_s
from envs.scenarios.scenario import CYC, PED, VEH, RoadFrame, Scenario

LANE_W = 3.5  # [m]
WALK = 8.5  # [m] sidewalk walking line from the road centre


def lane_lat(k: int) -> float:
    """Road-frame lateral offset [m] of the ego direction's lane k (0 inner, 1 curb)."""
    return (k + 0.5) * LANE_W


def oncoming_lat(k: int) -> float:
    """Lateral offset [m] of the oncoming direction's lane k (to the ego's left)."""
    return -(k + 0.5) * LANE_W


class Jaywalker(Scenario):
    """A pedestrian runs out from between vehicles stopped in the curb lane, across the ego's lane.

    The ego drives the inner lane; the pedestrian stands hidden between two stopped vehicles
    (occluded from the ego until it is close or the pedestrian steps out) and starts from
    standstill: constant velocity predicts it stays.
    """

    name = "jaywalker"
    green_lead_s = 3.0

    def choose_lane(self, rng):
        return 0

    def build(self, world, f: RoadFrame, rng):
        along = -30.0 + rng.uniform(-2, 2)
        for a in (-12.0, -5.8, 4.6, 10.8):  # stopped vehicles in the curb lane, a gap at the pedestrian
            self.add_actor(world, VEH, f.xy([along + a, along + a + 0.1], [lane_lat(1)] * 2), Program("hold"))
        speed = rng.uniform(2.2, 2.8)  # running out
        path = f.xy([along, along], [lane_lat(1) - 0.6, -WALK])
        prog = Program("hold", [(0.0, speed)], lead_s=self.lerp(2.0, 1.0), accel=3.0, occludable=True)
        self.add_actor(world, PED, path, prog)
        return f.xy(along, lane_lat(0))


class PedestrianGroup(Scenario):
    """A group waiting at the near crosswalk crosses against the light while the ego has green.

    They start from standstill, one after the other: constant velocity predicts them standing.
    """

    name = "ped_group"
    green_lead_s = 6.0

    def choose_lane(self, rng):
        return 1

    def build(self, world, f: RoadFrame, rng):
        n = int(rng.integers(4, 8))
        lead = self.lerp(3.0, 1.8)
        for _ in range(n):
            a0 = -12.0 + rng.uniform(-1.2, 1.2)
            lat0 = 8.0 + rng.uniform(0.0, 1.5)
            path = f.xy([a0, a0 + rng.uniform(-0.5, 0.5)], [lat0, -WALK])
            prog = Program("hold", [(0.0, rng.uniform(1.8, 2.4))], lead_s=lead - rng.uniform(0.0, 0.8), accel=2.5)
            self.add_actor(world, PED, path, prog)
        return f.xy(-12.0, lane_lat(1))


class RightTurnCrosswalk(Scenario):
    """The ego turns right on a fresh green; the exit crosswalk still holds pedestrians.

    Two stragglers finish crossing slowly (straight lines), and a jogger on the sidewalk beside the
    ego turns onto the crosswalk at the corner (a right hook): constant velocity sees it running
    parallel to the ego until it turns.
    """

    name = "right_turn_crosswalk"
    turn = "right"
    green_lead_s = 3.0

    def choose_lane(self, rng):
        return 1

    def build(self, world, f: RoadFrame, rng):
        for _ in range(2):
            start = rng.uniform(-6.0, 6.0)
            end = WALK if rng.random() < 0.5 else -WALK
            lat = 12.0 + rng.uniform(-0.8, 0.8)
            path = f.xy([start, end, end], [lat, lat, 30.0])  # across, then away along the sidewalk
            self.add_actor(world, PED, path, Program("cruise"), speed=rng.uniform(0.6, 1.0))
        jog = rng.uniform(2.4, 3.0) + 0.6 * self.difficulty
        conflict = f.xy(-lane_lat(1), 12.0)
        path = f.xy([-60.0, -8.5, -8.5, WALK + 2.0], [WALK, WALK, 12.0, 12.0])
        meet = 51.5 + 3.5 + (8.5 - lane_lat(1))  # the path's arc length at the conflict
        at = self.arrival_at(conflict) + self.lerp(0.9, 0.1)
        self.add_actor(world, PED, path, Program("cruise"), speed=jog, s=meet - jog * at)
        return conflict


class UnprotectedLeft(Scenario):
    """The ego turns left on green; an oncoming vehicle waiting at its stop line pulls away late.

    The oncoming vehicle starts from standstill (green for it too), so constant velocity predicts
    it stays at its line.
    """

    name = "unprotected_left"
    turn = "left"
    green_lead_s = 4.0

    def build(self, world, f: RoadFrame, rng):
        lat = oncoming_lat(int(rng.integers(2)))
        r = 10.0 + lane_lat(0)  # the ego's left arc: centre (-10, -10) in the road frame, this radius
        conflict_along = -10.0 + np.sqrt(r * r - (lat + 10.0) ** 2)
        start = 18.5 + rng.uniform(0.0, 2.0)
        accel = self.lerp(2.5, 3.5)
        lead = go_time_s(start - conflict_along, 13.0, accel) + self.lerp(0.6, 0.0)
        prog = Program("hold", [(0.0, 13.0)], lead_s=lead, accel=accel)
        self.add_actor(world, VEH, f.xy([start, -70.0], [lat, lat]), prog)
        return f.xy(conflict_along, lat)


class RedLightRunner(Scenario):
    """A vehicle on the crossing road pulls away from a halt mid-block and drives through its red.

    It crosses the ego's lane inside the box at full speed, never slowing for its light (its speed
    against a red is the cue once it moves; before, constant velocity sees it stand).
    """

    name = "red_light_runner"
    green_lead_s = 4.0

    def build(self, world, f: RoadFrame, rng):
        side = 1.0 if rng.random() < 0.5 else -1.0  # from the ego's left (towards +lat) or right
        along = -side * lane_lat(int(rng.integers(2)))  # its lane: crossing traffic keeps to its right
        start = rng.uniform(36.0, 44.0)
        ego_lat = lane_lat(self.lane)
        v, accel = 12.5, 3.0
        lead = go_time_s(start + side * ego_lat, v, accel) + self.lerp(0.4, 0.0)
        prog = Program("hold", [(0.0, v)], lead_s=lead, accel=accel)
        self.add_actor(world, VEH, f.xy([along, along], np.array([-start, 70.0]) * side), prog)
        return f.xy(along, ego_lat)


class CutIn(Scenario):
    """A slow vehicle in the adjacent lane pulls into the ego's lane just ahead of it, then halts.

    Its lateral move and its stop start at the trigger (stop and go): constant velocity sees
    neither coming.
    """

    name = "cut_in"
    green_lead_s = 3.0

    def build(self, world, f: RoadFrame, rng):
        other = 1 - self.lane
        merge_along = -28.0 + rng.uniform(-3, 3)
        conflict = f.xy(merge_along, lane_lat(self.lane))
        speed = rng.uniform(2.5, 4.0)
        over = 8.0
        lead = self.lerp(2.4, 1.4)
        start = merge_along - over - speed * (self.arrival_at(conflict) - lead)
        prog = Program(
            "cruise",
            [(0.0, speed), (over / speed, 0.0), (over / speed + 1.0, 6.0)],
            lead_s=lead,
            shift_m=lane_lat(other) - lane_lat(self.lane),  # + = to the left of travel
            shift_over_m=over,
            brake=3.0,
        )
        self.add_actor(world, VEH, f.xy([start, 60.0], [lane_lat(other)] * 2), prog, speed=speed)
        return conflict


class CyclistMerge(Scenario):
    """A cyclist in the curb lane swerves into the ego's lane round a vehicle stopped ahead of it.

    The stopped vehicle is the cue; the swerve starts at the trigger (constant velocity keeps the
    cyclist in its lane).
    """

    name = "cyclist_merge"
    green_lead_s = 3.0

    def choose_lane(self, rng):
        return 0

    def build(self, world, f: RoadFrame, rng):
        merge_along = -32.0 + rng.uniform(-3, 3)
        self.add_actor(world, VEH, f.xy([merge_along + 3.0, merge_along + 3.1], [lane_lat(1)] * 2), Program("hold"))
        conflict = f.xy(merge_along, lane_lat(0))
        speed = rng.uniform(4.5, 6.0)
        over = 6.0
        lead = self.lerp(1.8, 0.8)
        start = merge_along - over - speed * (self.arrival_at(conflict) - lead)
        prog = Program(
            "cruise",
            [(0.0, speed)],
            lead_s=lead,
            shift_m=lane_lat(1) + 0.5 - lane_lat(0),
            shift_over_m=over,
        )
        self.add_actor(world, CYC, f.xy([start, 60.0], [lane_lat(1) + 0.5] * 2), prog, speed=speed)
        return conflict


class CrowdDispersal(Scenario):
    """A dense crowd is still clearing the far crosswalk as the ego's light turns green.

    Some walk on, some turn back halfway (a change of direction). Two late ones run across from
    the curbs (from standstill) just after the crowd has left the ego's lane: an ego that goes as
    soon as its lane looks clear meets them in it. Their clock is set from the crowd's (scripted,
    so known at the start, ``crowd_clear_time``), not from the nominal ego, which the crowd holds up.
    """

    name = "crowd_dispersal"
    green_lead_s = 2.5
    lane_margin_m = 1.0  # [m] beyond the ego's lane edges that still counts as in its lane

    def build(self, world, f: RoadFrame, rng):
        n = int(rng.integers(10, 16))
        self._crowd, self._runners = [], []
        ego_lat = lane_lat(self.lane)
        self._band = (ego_lat - LANE_W / 2 - self.lane_margin_m, ego_lat + LANE_W / 2 + self.lane_margin_m)
        self._frame = f
        for _ in range(n):
            along = 12.0 + rng.uniform(-1.3, 1.3)
            lat0 = rng.uniform(-WALK + 1, WALK - 1)
            to = WALK + 1 if rng.random() < 0.5 else -WALK - 1
            if rng.random() < 0.3:  # turns back halfway
                mid = lat0 + (to - lat0) * rng.uniform(0.3, 0.6)
                path = f.xy([along, along + 0.3, along], [lat0, mid, -to])
            else:
                path = f.xy([along, along], [lat0, to])
            speed = rng.uniform(0.8, 1.4)
            self._crowd.append(self.add_actor(world, PED, path, Program("cruise"), speed=speed))
        for side in (1.0, -1.0):  # two late runners, one from each curb, into the ego's lane as it goes
            v = rng.uniform(2.8, 3.4)
            path = f.xy([12.5 + rng.uniform(-0.5, 0.5)] * 2, [side * (WALK + 1.0), -side * (WALK + 1)])
            reach = go_time_s(WALK + 1.0 - side * ego_lat, v, 3.0)  # [s] from its start to the lane centre
            delay = self.lerp(2.6, 1.8) + (side < 0) * 0.8 + rng.uniform(-0.3, 0.3)  # [s] after the lane clears
            self._runners.append(
                (self.add_actor(world, PED, path, Program("hold", [(0.0, v)], accel=3.0)), delay - reach)
            )
        return f.xy(12.0, ego_lat)

    def crowd_clear_time(self, now: float) -> float:
        """Sim time [s] at which the last of the crowd leaves the ego's lane band for good (``now``: its clock's start)."""
        lo, hi = self._band
        clear = now
        for a in self._crowd:
            lat = (a.path - self._frame.center) @ self._frame.r  # [P]
            inside = np.flatnonzero((lat >= lo) & (lat <= hi) & (a.cum >= a.s))
            if inside.size and a.speed > 0:
                clear = max(clear, now + (float(a.cum[inside[-1]]) - a.s) / a.speed)
        return clear

    def before_warm_up(self, world, how) -> None:
        super().before_warm_up(world, how)
        clear = self.crowd_clear_time(world.time)
        for actor, offset in self._runners:
            actor.program.trigger_at = clear + offset


class LeftTurnAcross(Scenario):
    """An oncoming vehicle waiting in the inner lane turns left across the ego's path as it comes.

    It stands at its stop line on green (yielding, the cue) and pulls away into its turn as the
    ego arrives: constant velocity predicts it stays.
    """

    name = "left_turn_across"
    green_lead_s = 6.0

    def build(self, world, f: RoadFrame, rng):
        m = world.map
        opposite = (self.arm + 2) % 4
        far = m.centers[self.intersection] + f.u * m.config.block_m
        nb = int(np.argmin(np.hypot(*(m.centers - far).T)))
        if np.hypot(*(m.centers[nb] - far)) < 1.0:
            approach = m.seg_of[("road", nb, (opposite + 2) % 4, 0)]
        else:  # the far side is the map edge
            approach = m.seg_of[("entry", self.intersection, opposite, 0)]
        left = m.seg_of[("left", self.intersection, opposite, 0)]
        path = m.route_polyline([approach, left, int(m.seg_succ[left, 0])])
        ego_line = f.xy(np.linspace(-10, 10, 81), np.full(81, lane_lat(self.lane)))
        d = np.hypot(*(path[:, None] - ego_line[None]).transpose(2, 0, 1))
        i, j = np.unravel_index(np.argmin(d), d.shape)
        cum = np.r_[0.0, np.cumsum(np.hypot(*np.diff(path, axis=0).T))]
        start = float(m.seg_stop_s[approach]) - 2.6  # its front at the stop line
        v, accel = 7.0, self.lerp(2.0, 2.8)
        lead = go_time_s(float(cum[i]) - start, v, accel) + self.lerp(0.5, 0.0)
        self.add_actor(world, VEH, path, Program("hold", [(0.0, v)], lead_s=lead, accel=accel), s=start)
        return ego_line[j]


FAMILIES: dict[str, type[Scenario]] = {
    cls.name: cls
    for cls in (
        Jaywalker,
        PedestrianGroup,
        RightTurnCrosswalk,
        UnprotectedLeft,
        RedLightRunner,
        CutIn,
        CyclistMerge,
        CrowdDispersal,
        LeftTurnAcross,
    )
}
