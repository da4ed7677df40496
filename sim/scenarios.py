"""Seeded traffic scenarios: road layout, actors with trajectories, and the ground truth.

World frame (metres): the road runs along +z, x to the right, y up. The ego camera is at
``(0, CAMERA_HEIGHT_M, ego_speed * t)`` looking along +z; the ego footprint is 1.8 m wide and
ends ``EGO_FRONT_M`` = 2 m ahead of the camera (front bumper).
Lanes (centre x): ego 0, left (same direction) -3.5, oncoming -7.0; parking strip 1.75..3.75,
right sidewalk 3.75..6.5 (buildings beyond), left sidewalk -11.5..-8.75 (buildings beyond).

Scenarios (``SCENARIOS``): ``normal`` (no risky object), ``rush-out`` (a pedestrian runs out
from between parked vehicles behind a van, or, in clips of 2.5 s or more, a car bursts out of a
side street behind a building corner), ``cut-in`` (a car in the left lane changes into the ego
lane and brakes), ``lane-merge`` (a parked car pulls out into the ego lane in front),
``oncoming-veer`` (an oncoming car veers into the ego lane and swerves back). Speeds, distances
and timings are drawn from the seed; timings scale with the clip duration (at least
``MIN_ANOMALY_DURATION_S``).

Ground truth: ``accident_s`` is the first time the gap between the ego footprint and the risky
object's footprint (axis-aligned boxes on the ground) comes within 1 cm of its minimum over the
clip and the 3 s after it. ``anomaly_start_s`` is the start of the manoeuvre, except for
rush-out where it is the first frame in which the risky object is visible (set by the renderer).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eventad.runtime.core.errors import InputError

CLASSES = ("vehicle", "pedestrian")
VEHICLE, PEDESTRIAN = 0, 1
SCENARIOS = ("normal", "rush-out", "cut-in", "lane-merge", "oncoming-veer")
ANOMALY_SCENARIOS = SCENARIOS[1:]
CONDITIONS = ("day", "low-light", "glare")
MAX_TRACKS = 30
MIN_ANOMALY_DURATION_S = 1.5

CAMERA_HEIGHT_M = 1.4
LANE_W = 3.5
EGO_LANE_X, LEFT_LANE_X, ONCOMING_X = 0.0, -3.5, -7.0
PARK_X = 2.75  # centre of the parking strip (1.75..3.75)
CURB_R, BUILD_R = 3.75, 6.5
CURB_L, BUILD_L = -8.75, -11.5
EGO_HALF_WIDTH, EGO_LENGTH = 0.9, 4.2
EGO_FRONT_M = 2.0  # the ego front bumper is this far ahead of the camera
TRAJ_DT_S = 0.01  # trajectory sampling step
HORIZON_S = 3.0  # extra time simulated after the clip (accident search)
POST_ACCIDENT_S = 0.5  # anomaly_end = min(accident + this, clip end)

# vehicle body types: (kind, width, height, length)
CAR_TYPES = (
    ("sedan", 1.8, 1.45, 4.5),
    ("hatchback", 1.75, 1.5, 3.9),
    ("suv", 1.9, 1.75, 4.7),
    ("van", 2.0, 2.3, 5.2),
)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Footprint centre (x, z) in world metres, sampled at times ``t`` (s); linear in between."""

    t: np.ndarray
    x: np.ndarray
    z: np.ndarray

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(t, self.t, self.x), np.interp(t, self.t, self.z)

    @staticmethod
    def static(x: float, z: float, t_end: float) -> Trajectory:
        return Trajectory(np.array([0.0, t_end]), np.array([x, x]), np.array([z, z]))


@dataclass(frozen=True, eq=False)
class Actor:
    """A tracked object: a vehicle (box) or a pedestrian (billboard of depth 0.3 m)."""

    track_id: int
    class_id: int  # index into CLASSES
    kind: str  # sedan / hatchback / suv / van / pedestrian
    width: float  # across the heading, m
    height: float  # m
    length: float  # along the heading, m
    heading: str  # "+z" (same as ego), "-z" (oncoming), "-x" (towards the road from the right)
    traj: Trajectory
    appearance: int  # texture seed
    role: str  # parked / traffic / walker / risky

    def footprint(self, t: float | np.ndarray):
        """Ground box (x0, x1, z0, z1) in world metres at time(s) ``t``."""
        x, z = self.traj.at(t)
        if self.heading in ("+z", "-z"):
            hx, hz = self.width / 2, self.length / 2
        else:
            hx, hz = self.length / 2, self.width / 2
        return x - hx, x + hx, z - hz, z + hz

    def with_track_id(self, track_id: int) -> Actor:
        return Actor(
            track_id,
            self.class_id,
            self.kind,
            self.width,
            self.height,
            self.length,
            self.heading,
            self.traj,
            self.appearance,
            self.role,
        )


@dataclass(frozen=True)
class Building:
    """An axis-aligned block beside the road, x0..x1, z0..z1 (world m), ``height`` m."""

    x0: float
    x1: float
    z0: float
    z1: float
    height: float
    appearance: int


@dataclass(frozen=True, eq=False)
class SceneSpec:
    """Everything the renderer needs for one clip, plus the ground truth known in advance."""

    scenario: str
    condition: str
    seed: int
    duration_s: float
    ego_speed: float  # m/s, constant
    actors: tuple[Actor, ...]
    buildings: tuple[Building, ...]
    poles: tuple[tuple[float, float], ...]  # (x, z) world
    risky_track_ids: tuple[int, ...]
    anomaly_start_s: float | None  # None with start_from_visibility: first visible frame
    start_from_visibility: bool
    accident_s: float | None
    details: dict = field(default_factory=dict)  # scenario parameters drawn from the seed

    def ego_z(self, t: float | np.ndarray) -> np.ndarray:
        return self.ego_speed * np.asarray(t, dtype=np.float64)


def smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _smooth_integral(u: np.ndarray) -> np.ndarray:
    """Integral of smoothstep from 0 to u (u >= 0): u^3 - u^4/2 on [0, 1], then linear."""
    v = np.clip(u, 0.0, 1.0)
    return v**3 - v**4 / 2 + np.maximum(u - 1.0, 0.0)


def _times(t_end: float) -> np.ndarray:
    return np.arange(0.0, t_end + TRAJ_DT_S / 2, TRAJ_DT_S)


def box_gap(a: tuple, b: tuple) -> np.ndarray:
    """Euclidean gap between ground boxes (x0, x1, z0, z1) (0 when they overlap)."""
    dx = np.maximum(0.0, np.maximum(a[0] - b[1], b[0] - a[1]))
    dz = np.maximum(0.0, np.maximum(a[2] - b[3], b[2] - a[3]))
    return np.hypot(dx, dz)


def closest_approach_s(ego_speed: float, actor: Actor, t_end: float) -> float:
    """First time the ego-to-actor gap comes within 1 cm of its minimum over [0, t_end]."""
    t = _times(t_end)
    ez = ego_speed * t
    ego = (
        np.full_like(t, -EGO_HALF_WIDTH),
        np.full_like(t, EGO_HALF_WIDTH),
        ez + EGO_FRONT_M - EGO_LENGTH,
        ez + EGO_FRONT_M,
    )
    gap = box_gap(ego, actor.footprint(t))
    return float(t[np.flatnonzero(gap <= gap.min() + 0.01)[0]])


class _Builder:
    """Collects actors while a scenario is laid out; assigns track ids at the end."""

    def __init__(self, rng: np.random.Generator, duration: float, ego_speed: float):
        self.rng = rng
        self.duration = duration
        self.t_end = duration + HORIZON_S
        self.v = ego_speed
        self.actors: list[Actor] = []
        self.reserved: list[tuple[float, float]] = []  # parking-strip z intervals kept free

    def vehicle(self, kind_row, heading: str, traj: Trajectory, role: str) -> Actor:
        kind, w, h, length = kind_row
        a = Actor(
            0, VEHICLE, kind, w, h, length, heading, traj, int(self.rng.integers(2**31)), role
        )
        self.actors.append(a)
        return a

    def pedestrian(self, height: float, traj: Trajectory, role: str) -> Actor:
        a = Actor(
            0,
            PEDESTRIAN,
            "pedestrian",
            0.55,
            height,
            0.3,
            "+z",
            traj,
            int(self.rng.integers(2**31)),
            role,
        )
        self.actors.append(a)
        return a

    def car_type(self, allow_van: bool = True):
        rows = CAR_TYPES if allow_van else CAR_TYPES[:3]
        return rows[int(self.rng.integers(len(rows)))]

    def parked_cars(self, z_lo: float, z_hi: float) -> None:
        z = z_lo + self.rng.uniform(0, 4)
        while z < z_hi:
            row = self.car_type()
            length = row[3]
            z0, z1 = z, z + length
            if not any(z1 > r0 and z0 < r1 for r0, r1 in self.reserved):
                x = PARK_X + self.rng.uniform(-0.15, 0.15)
                self.vehicle(row, "+z", Trajectory.static(x, z + length / 2, self.t_end), "parked")
            z = z1 + self.rng.uniform(1.0, 9.0)

    def walkers(self, n: int) -> None:
        for _ in range(n):
            right = self.rng.random() < 0.6
            x = self.rng.uniform(4.4, 5.9) if right else self.rng.uniform(-11.0, -9.4)
            z0 = self.rng.uniform(8.0, 50.0)
            speed = self.rng.uniform(1.0, 1.6) * (1 if self.rng.random() < 0.5 else -1)
            t = _times(self.t_end)
            traj = Trajectory(t, np.full_like(t, x), z0 + speed * t)
            self.pedestrian(self.rng.uniform(1.5, 1.9), traj, "walker")

    def oncoming(self, n: int, speed: float, z_starts: list[float]) -> None:
        t = _times(self.t_end)
        for z0 in z_starts[:n]:
            x = ONCOMING_X + self.rng.uniform(-0.2, 0.2)
            traj = Trajectory(t, np.full_like(t, x), z0 - speed * t)
            self.vehicle(self.car_type(), "-z", traj, "traffic")

    def lane_follower(self, x_lane: float, z_rel0: float, rel_speed: float) -> None:
        t = _times(self.t_end)
        traj = Trajectory(
            t,
            np.full_like(t, x_lane + self.rng.uniform(-0.15, 0.15)),
            z_rel0 + (self.v + rel_speed) * t,
        )
        self.vehicle(self.car_type(), "+z", traj, "traffic")

    def finish(self, risky: list[Actor]) -> tuple[tuple[Actor, ...], tuple[int, ...]]:
        """Assign shuffled track ids 1..30; drop the farthest parked cars beyond 30 objects."""
        actors = list(self.actors)
        if len(actors) > MAX_TRACKS:
            parked = sorted(
                (a for a in actors if a.role == "parked"), key=lambda a: -float(a.traj.z[0])
            )
            drop = {id(a) for a in parked[: len(actors) - MAX_TRACKS]}
            actors = [a for a in actors if id(a) not in drop]
        ids = self.rng.permutation(np.arange(1, MAX_TRACKS + 1))[: len(actors)]
        out = tuple(a.with_track_id(int(i)) for a, i in zip(actors, ids, strict=True))
        risky_ids = tuple(int(ids[actors.index(r)]) for r in risky)
        return out, risky_ids


def _buildings(rng: np.random.Generator, z_hi: float, corner_r: float | None) -> list[Building]:
    """Blocks on both sides from z = -20 to ``z_hi`` (side streets of 8-12 m between some).

    ``corner_r``: a right block without setback ends exactly there (12-25 m long) and a side
    street of 10.5-12.5 m follows (the rush-out occluder).
    """
    out = []
    for side in ("right", "left"):
        forced = None
        if side == "right" and corner_r is not None:
            forced = (corner_r - rng.uniform(12, 25), corner_r)
        z = -20.0
        while z < z_hi:
            z_end = z + rng.uniform(10, 35)
            gap = rng.uniform(8, 12) if rng.random() < 0.25 else 0.0
            setback = rng.uniform(0, 1.5)
            if forced is not None and z_end + gap > forced[0]:
                if forced[0] - z >= 4:  # a block up to the corner block
                    z_end, gap = forced[0], 0.0
                else:
                    z, z_end, gap, setback = forced[0], forced[1], rng.uniform(10.5, 12.5), 0.0
                    forced = None
            height = rng.uniform(6, 22)
            if side == "right":
                x0, x1 = BUILD_R + setback, BUILD_R + setback + 12
            else:
                x0, x1 = BUILD_L - setback - 12, BUILD_L - setback
            out.append(Building(x0, x1, z, z_end, height, int(rng.integers(2**31))))
            z = z_end + gap
    return out


def _poles(rng: np.random.Generator, z_hi: float) -> list[tuple[float, float]]:
    out = []
    for x in (4.05, -9.05):
        z = rng.uniform(0, 20)
        while z < z_hi:
            out.append((x, z))
            z += rng.uniform(22, 30)
    return out


def _crossing(
    b: _Builder,
    D: float,
    t_move: float,
    x0: float,
    speed: float,
    max_speed: float,
    d: float,
    z_max: float,
) -> tuple[float, float]:
    """Speed and time at which an object starting at lateral ``x0`` reaches the ego lane centre.

    The object should cross by 0.72 D and the ego reach it (closest approach, about
    (d - EGO_FRONT_M) / v later) by 0.9 D, so the object speeds up (to ``max_speed``) in short
    clips; the ego slows down so that the object, at ``d`` m ahead when crossing, lies within
    ``z_max`` m at t = 0. Updates ``b.v``; returns (speed, t_cross).
    """
    for _ in range(4):
        deadline = min(0.72 * D, 0.9 * D - (d - EGO_FRONT_M) / b.v)
        deadline = max(deadline, t_move + x0 / max_speed)
        if t_move + x0 / speed > deadline:
            speed = min(max_speed, x0 / (deadline - t_move))
        t_cross = t_move + x0 / speed
        b.v = min(b.v, (z_max - d) / t_cross)
    return speed, t_cross


def _rush_out(b: _Builder, D: float) -> tuple[list[Actor], dict, float | None]:
    rng = b.rng
    t = _times(b.t_end)
    # pedestrian from between parked cars, hidden by a van (always in clips under 2.5 s: a car
    # from a side street needs more time to reach the road)
    if rng.random() < 0.65 or D < 2.5:
        x0 = rng.uniform(2.45, 2.8)
        t_move = rng.uniform(0.3, 0.45) * D
        v_p = rng.uniform(2.5, 4.0)
        d = EGO_FRONT_M + rng.uniform(1.0, 3.5)
        gap = rng.uniform(0.2, 0.6)
        # the van's far end at most 27 m away at t = 0, so that it hides the pedestrian
        v_p, t_cross = _crossing(b, D, t_move, x0, v_p, 6.0, d, 27.0 + gap)
        z_p = d + b.v * t_cross
        x_end = -7.5
        x = np.where(t < t_move, x0, np.maximum(x0 - v_p * (t - t_move), x_end))
        ped = b.pedestrian(rng.uniform(1.2, 1.85), Trajectory(t, x, np.full_like(t, z_p)), "risky")
        van_len = rng.uniform(4.8, 5.6)
        van_far = z_p - 0.15 - gap
        van = ("van", 2.0, rng.uniform(2.2, 2.6), van_len)
        b.vehicle(van, "+z", Trajectory.static(PARK_X, van_far - van_len / 2, b.t_end), "parked")
        b.reserved.append((van_far - van_len - 1.0, z_p + 3.0))
        details = {
            "risky": "pedestrian",
            "occluder": "van",
            "t_move_s": t_move,
            "speed_mps": v_p,
            "cross_distance_m": d,
        }
        return [ped], details, None
    # a car bursting out of a side street, hidden by the building corner
    length, width = 4.4, 1.8
    front = BUILD_R + rng.uniform(2.5, 3.5)  # deep enough in the side street to stay hidden
    x0 = front + length / 2
    t_move = rng.uniform(0.3, 0.4) * D
    v_c = rng.uniform(6.0, 9.0)
    d = EGO_FRONT_M + rng.uniform(2.5, 5.0)
    v_c, t_cross = _crossing(b, D, t_move, x0, v_c, 14.0, d, 45.0)
    z_c = d + b.v * t_cross
    x = np.where(t < t_move, x0, np.maximum(x0 - v_c * (t - t_move), -5.5))
    car = b.vehicle(
        ("sedan", width, 1.45, length), "-x", Trajectory(t, x, np.full_like(t, z_c)), "risky"
    )
    corner = z_c - width / 2 - rng.uniform(0.6, 1.2)
    b.reserved.append((corner - 1.0, corner + 12.0))  # keep the side-street mouth clear
    details = {
        "risky": "vehicle",
        "occluder": "building corner",
        "t_move_s": t_move,
        "speed_mps": v_c,
        "cross_distance_m": d,
        "corner_z_m": corner,
    }
    return [car], details, None


def _cut_in(b: _Builder, D: float) -> tuple[list[Actor], dict, float]:
    rng = b.rng
    t = _times(b.t_end)
    t_s = rng.uniform(0.3, 0.42) * D
    t_lc = min(rng.uniform(0.9, 1.4), 0.45 * D)
    t_acc = min(t_s + t_lc + rng.uniform(0.0, 0.3), 0.9 * D)
    row = b.car_type(allow_van=False)
    g0 = rng.uniform(9.0, 14.0)
    g_min = EGO_FRONT_M + row[3] / 2 + rng.uniform(0.6, 1.5)
    x = LEFT_LANE_X + (EGO_LANE_X - LEFT_LANE_X) * smoothstep((t - t_s) / t_lc)
    g = g0 - (g0 - g_min) * smoothstep((t - t_s) / (t_acc - t_s))
    car = b.vehicle(row, "+z", Trajectory(t, x, b.v * t + g), "risky")
    return (
        [car],
        {"lane_change_s": t_lc, "start_gap_m": g0, "min_gap_m": g_min - row[3] / 2 - EGO_FRONT_M},
        t_s,
    )


def _lane_merge(b: _Builder, D: float) -> tuple[list[Actor], dict, float]:
    rng = b.rng
    t = _times(b.t_end)
    t_s = rng.uniform(0.3, 0.42) * D
    T = min(rng.uniform(1.2, 1.8), 0.45 * D)
    row = b.car_type(allow_van=False)
    g_min = EGO_FRONT_M + row[3] / 2 + rng.uniform(0.8, 2.0)
    g0 = g_min + b.v * T / 2
    z_m = b.v * t_s + g0
    x = PARK_X - (PARK_X - EGO_LANE_X) * smoothstep((t - t_s) / (0.8 * T))
    z = z_m + b.v * T * _smooth_integral(np.maximum(t - t_s, 0.0) / T)
    car = b.vehicle(row, "+z", Trajectory(t, x, z), "risky")
    b.reserved.append((z_m - row[3] / 2 - 1.5, z_m + row[3] / 2 + 2.0))
    return (
        [car],
        {"merge_s": T, "start_gap_m": g0, "min_gap_m": g_min - row[3] / 2 - EGO_FRONT_M},
        t_s,
    )


def _oncoming_veer(b: _Builder, D: float) -> tuple[list[Actor], dict, float]:
    rng = b.rng
    t = _times(b.t_end)
    v_o = rng.uniform(8.0, 12.0)
    t_peak = rng.uniform(0.6, 0.75) * D
    t_v = min(rng.uniform(0.8, 1.1), 0.3 * D)
    t_s = t_peak - t_v
    t_back = rng.uniform(0.6, 0.9)
    d_peak = rng.uniform(7.0, 11.0)
    x_min = rng.uniform(-1.6, -0.6)
    z0 = d_peak + (v_o + b.v) * t_peak
    x = (
        ONCOMING_X
        + (x_min - ONCOMING_X) * smoothstep((t - t_s) / t_v)
        - (x_min - ONCOMING_X) * smoothstep((t - t_peak) / t_back)
    )
    car = b.vehicle(b.car_type(allow_van=False), "-z", Trajectory(t, x, z0 - v_o * t), "risky")
    b.oncoming(2, v_o, [z0 + rng.uniform(25, 40), z0 + rng.uniform(55, 75)])
    return [car], {"oncoming_speed_mps": v_o, "veer_s": t_v, "closest_lateral_x_m": x_min}, t_s


def build_scene(scenario: str, seed: int, duration_s: float, condition: str = "day") -> SceneSpec:
    """Lay out one clip of ``duration_s`` seconds for ``scenario`` under ``condition``."""
    if scenario not in SCENARIOS:
        raise InputError("--scenario", "", expected=" | ".join(SCENARIOS), got=repr(scenario))
    if condition not in CONDITIONS:
        raise InputError("--condition", "", expected=" | ".join(CONDITIONS), got=repr(condition))
    if scenario != "normal" and duration_s < MIN_ANOMALY_DURATION_S:
        raise InputError(
            "--frames/--fps",
            f"scenario {scenario} needs a longer clip",
            expected=f"frames / fps >= {MIN_ANOMALY_DURATION_S} s",
            got=f"{duration_s:.3f} s",
        )
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, SCENARIOS.index(scenario)])
    D = float(duration_s)
    b = _Builder(rng, D, rng.uniform(7.0, 12.0))
    risky: list[Actor] = []
    details: dict = {}
    start: float | None = None
    corner = None
    if scenario == "rush-out":
        risky, details, start = _rush_out(b, D)
        corner = details.get("corner_z_m")
    elif scenario == "cut-in":
        risky, details, start = _cut_in(b, D)
    elif scenario == "lane-merge":
        risky, details, start = _lane_merge(b, D)
    elif scenario == "oncoming-veer":
        risky, details, start = _oncoming_veer(b, D)
    v = b.v
    z_hi = v * D + 70.0
    # background traffic, kept clear of the risky manoeuvre
    b.parked_cars(2.0, v * D + 55.0)
    if scenario != "oncoming-veer":
        speed = rng.uniform(8.0, 13.0)
        n = int(rng.integers(1, 4))
        starts = sorted(rng.uniform(20, 90, size=n))
        starts = [s + 18 * i for i, s in enumerate(starts)]
        b.oncoming(n, speed, starts)
    if scenario == "normal" and rng.random() < 0.6:
        b.lane_follower(EGO_LANE_X, rng.uniform(18, 35), rng.uniform(-0.8, 0.8))
    elif scenario in ("cut-in", "lane-merge", "rush-out") and rng.random() < 0.5:
        b.lane_follower(EGO_LANE_X, rng.uniform(36, 50), rng.uniform(0.0, 1.0))
    if scenario in ("normal", "rush-out", "lane-merge") and rng.random() < 0.6:
        b.lane_follower(LEFT_LANE_X, rng.uniform(10, 40), rng.uniform(-1.5, 3.0))
    b.walkers(int(rng.integers(2, 6)))
    actors, risky_ids = b.finish(risky)
    accident = None
    if risky:
        risky_actor = next(a for a in actors if a.track_id == risky_ids[0])
        accident = closest_approach_s(v, risky_actor, D + HORIZON_S)
    details = {
        k: round(float(val), 4) if isinstance(val, float) else val for k, val in details.items()
    }
    details["ego_speed_mps"] = round(float(v), 4)
    return SceneSpec(
        scenario=scenario,
        condition=condition,
        seed=int(seed),
        duration_s=D,
        ego_speed=float(v),
        actors=actors,
        buildings=tuple(_buildings(rng, z_hi, corner)),
        poles=tuple(_poles(rng, z_hi)),
        risky_track_ids=risky_ids,
        anomaly_start_s=start,
        start_from_visibility=scenario == "rush-out",
        accident_s=accident,
        details=details,
    )


def ground_truth(spec: SceneSpec, first_visible_us: dict[int, int], clip_end_us: int) -> dict:
    """The clip.json ``ground_truth`` object (times in integer microseconds).

    ``first_visible_us``: track id -> timestamp of the first frame where it is visible.
    """
    if not spec.risky_track_ids:
        return {
            "risky_track_ids": [],
            "anomaly_start_us": None,
            "anomaly_end_us": None,
            "accident_us": None,
        }
    rid = spec.risky_track_ids[0]
    if spec.start_from_visibility:
        start = first_visible_us.get(rid)
        if start is None:  # never seen: fall back to the closest approach
            start = int(round(spec.accident_s * 1e6))
    else:
        start = int(round(spec.anomaly_start_s * 1e6))
    accident = int(round(spec.accident_s * 1e6))
    end = min(accident + int(POST_ACCIDENT_S * 1e6), clip_end_us)
    end = max(end, start + 1)
    return {
        "risky_track_ids": [int(i) for i in spec.risky_track_ids],
        "anomaly_start_us": int(start),
        "anomaly_end_us": int(end),
        "accident_us": accident,
    }
