"""One grasp trial: the YuMi executes a planned grasp in a freshly built world and the outcome is
measured against the scene's true geometry.

The sequence: choose the arm (and which way round the jaws go) whose inverse kinematics reach
the pre-grasp, the grasp and the lift pose; put that arm at the pre-grasp, 10 cm back along the
approach, fingers open to the grasp's opening; approach in a straight line; close with 20 N per finger; lift 10 cm
straight up; hold 2 s. Outcomes:

  unreachable  no arm reaches every pose of the path within the IK tolerance;
  collided     the robot touches the table or another object at the pre-grasp or on the
               approach (or touches the target with anything but its fingers);
  missed       once closed, no object is held between the two fingers;
  slipped      an object was held, but at the end it has not risen `success_height` or has
               lost a finger;
  lifted       the held object rose at least `success_height` and both fingers touch it.

Execution error: the executed grasp is the planned one moved by a seeded random offset
(`position_noise`, `angle_noise_deg`), a real robot's calibration error; the seed fixes it,
and pybullet's DIRECT mode is deterministic, so the same seed gives the same trial.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Annotated

import numpy as np

from pipeline.engine.params import NonNegativeFloat, ParamError, PositiveFloat, Range
from pipeline.robots.yumi import tables as T
from pipeline.sim.ik import IkSolver
from pipeline.sim.world import SceneObject, SimConfig, World

OUTCOMES = ("lifted", "slipped", "missed", "collided", "unreachable")

Speed = Annotated[float, Range(0.001, 10)]
"""A speed in m/s: at least 1 mm/s, so that a trial's simulated time stays bounded."""
Seconds = Annotated[float, Range(0, 60)]
"""A wait in simulated seconds."""


@dataclass
class TrialConfig:
    pregrasp_distance: Annotated[float, Range(0, 1, lo_open=True)] = 0.10
    """How far back along the approach the gripper starts, metres."""
    approach_speed: Speed = 0.10
    """m/s along the approach."""
    close_seconds: Annotated[float, Range(0, 60, lo_open=True)] = 0.6
    """Time given to the fingers to close."""
    lift_height: Annotated[float, Range(0, 1, lo_open=True)] = 0.10
    """Straight up after closing, metres."""
    lift_speed: Speed = 0.10
    """m/s."""
    hold_seconds: Seconds = 2.0
    """Held still at the top before the outcome is taken."""
    success_height: PositiveFloat = 0.08
    """The held object must rise this far (80 % of the lift), metres."""
    settle_seconds: Seconds = 0.25
    """The objects settle before the robot moves (a scene.json from elsewhere, or one dropped
    with other shapes, is not exactly at rest in this world)."""
    position_noise: NonNegativeFloat = 0.001
    """Standard deviation of the execution error of the grasp centre, per axis, metres (a
    well-calibrated camera-to-robot transform; the YuMi's own repeatability is 0.02 mm)."""
    angle_noise_deg: Annotated[float, Range(0, 180)] = 0.5
    """Standard deviation of the execution error of the gripper's orientation, degrees."""
    waypoint_spacing: Annotated[float, Range(1e-4, 1)] = 0.01
    """IK waypoints along the approach and the lift, metres apart."""
    max_joint_step: Annotated[float, Range(0, 2 * np.pi, lo_open=True)] = 0.3
    """Largest joint change between waypoints (rad); larger means the IK jumped branches."""
    track_tolerance: PositiveFloat = 0.005
    """At the end of the approach the tool must be this close to the grasp pose, metres; farther
    means the arm was stopped by something."""

    def check_params(self) -> None:
        if self.success_height > self.lift_height:
            raise ParamError("success_height", f"expected at most lift_height = {self.lift_height:g} (the object "
                                             f"rises no further than the lift), got {self.success_height:g}")


@dataclass
class Grasp:
    centre: np.ndarray
    """(3,) world; the fingertips' centre reaches it."""
    closing: np.ndarray
    """(3,) unit, the jaws close along it."""
    approach: np.ndarray
    """(3,) unit, the gripper moves along it."""
    opening: float | None = None
    """Distance between the finger pads on the approach, metres (None: fully open)."""

    def tool_pose(self) -> np.ndarray:
        """(4, 4): x the closing axis, z the approach, origin at the centre."""
        from pipeline.grasp.collision import grasp_frames

        x, y, z = (v[0] for v in grasp_frames(self.closing[None], self.approach[None]))
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, y, z], 1)
        pose[:3, 3] = self.centre
        return pose


@dataclass
class TrialResult:
    outcome: str
    arm: str | None = None
    target: str | None = None
    """The object nearest the planned contacts (None: no object within 2 cm)."""
    held: str | None = None
    """The object between the fingers after closing."""
    lift_height: float = 0.0
    """How far the held (else the target) object rose, metres."""
    finger_contacts: dict[str, int] = field(default_factory=dict)
    """Contact points of each finger with the held object at the end."""
    opening_after_close: float | None = None
    collided_with: str | None = None
    ik_position_error: float | None = None
    """Worst tool-position error of the chosen IK path by forward kinematics, metres."""
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    seed: int = 0
    detail: str = ""

    def to_json(self) -> dict:
        return asdict(self)


Recorder = Callable[[World, "YumiInWorld", float], None]  # noqa: F821


def perturb(grasp: Grasp, rng: np.random.Generator, config: TrialConfig) -> Grasp:
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot = Rotation.from_rotvec(axis * np.radians(config.angle_noise_deg) * rng.normal()).as_matrix()
    return Grasp(grasp.centre + rng.normal(0.0, config.position_noise, 3), rot @ grasp.closing, rot @ grasp.approach,
                 grasp.opening)


def _line(start: np.ndarray, end: np.ndarray, spacing: float) -> list[np.ndarray]:
    """Poses (4, 4) from start to end, same rotation, at most `spacing` apart."""
    n = max(1, int(np.ceil(np.linalg.norm(end[:3, 3] - start[:3, 3]) / spacing)))
    out = []
    for k in range(n + 1):
        p = start.copy()
        p[:3, 3] = start[:3, 3] + (end[:3, 3] - start[:3, 3]) * k / n
        out.append(p)
    return out


@dataclass
class _Path:
    arm: str
    approach: list[np.ndarray]
    """Joint states from the pre-grasp to the grasp."""
    lift: list[np.ndarray]
    worst_error: float


def plan_path(ik: IkSolver, grasp: Grasp, config: TrialConfig, rng: np.random.Generator) -> tuple[_Path | None, str]:
    """The arm and joint waypoints of the approach and the lift, or None and why not."""
    grasp_pose = grasp.tool_pose()
    flipped = grasp_pose @ np.diag([-1.0, -1.0, 1.0, 1.0])  # the same grasp with the jaws swapped
    options = []
    for arm in ("r", "l"):
        for pose in (grasp_pose, flipped):
            sol = ik.solve(arm, pose, rng=rng)
            if sol.ok:
                home = np.asarray(T.home_chain(arm))
                options.append((float(np.abs(sol.q - home).sum()), arm, pose, sol))
    if not options:
        return None, "no arm reaches the grasp pose"
    why = ""
    for _, arm, pose, sol in sorted(options, key=lambda o: o[0]):
        pre = pose.copy()
        pre[:3, 3] -= config.pregrasp_distance * pose[:3, 2]
        top = pose.copy()
        top[2, 3] += config.lift_height
        path, worst = [], 0.0
        ok = True
        for segment, start, end in (("approach", pose, pre), ("lift", pose, top)):
            q = sol.q
            states = [q]
            for target in _line(start, end, config.waypoint_spacing)[1:]:
                s = ik.solve(arm, target, seed_q=q, rng=rng)
                if not s.ok or np.max(np.abs(s.q - q)) > config.max_joint_step:
                    ok, why = False, f"the {segment} leaves the reach of arm {arm}"
                    break
                worst = max(worst, s.position_error)
                q = s.q
                states.append(q)
            if not ok:
                break
            path.append(states)
        if ok:
            return _Path(arm, path[0][::-1], path[1], max(worst, sol.position_error)), ""
    return None, why


def _follow(world: World, robot, arm: str, states: list[np.ndarray], seconds: float,
            each_step: Callable[[], bool] | None, recorder, log_every: int) -> bool:
    """Drive the arm through joint states, evenly in time, over `seconds`; each_step returning
    False stops it. Returns whether it went the whole way."""
    steps = max(1, round(seconds / world.config.time_step))
    states = np.asarray(states)
    u = np.linspace(0.0, len(states) - 1, steps + 1)
    rate = (len(states) - 1) / seconds
    for k in range(1, steps + 1):
        i = min(int(u[k]), len(states) - 2)
        f = u[k] - i
        q = states[i] * (1 - f) + states[i + 1] * f
        robot.drive(arm, q, (states[i + 1] - states[i]) * rate)
        world.step()
        if recorder and k % log_every == 0:
            recorder(world, robot, world.time)
        if each_step is not None and not each_step():
            return False
    return True


def _wait(world: World, robot, seconds: float, recorder, log_every: int) -> None:
    for k in range(round(seconds / world.config.time_step)):
        world.step()
        if recorder and k % log_every == 0:
            recorder(world, robot, world.time)


def nearest_object(objects: list[SceneObject], points: np.ndarray, within: float = 0.02) -> int | None:
    """Index of the object whose surface is nearest the points (mean distance), if within `within`."""
    best, best_d = None, within
    for k, o in enumerate(objects):
        d = float(np.mean(o.surface_distance(points)))
        if d < best_d:
            best, best_d = k, d
    return best


def run_trial(objects: list[SceneObject], table_friction: float, urdf, sim: SimConfig, ik: IkSolver,
              grasp: Grasp, target: int | None, seed: int, config: TrialConfig | None = None,
              recorder: Recorder | None = None, log_every: int = 8,
              after: Callable[[World, TrialResult], None] | None = None) -> TrialResult:
    """Execute one grasp from a fresh world. `target` is the index of the object it is meant for.
    `after(world, result)` is called with the world as the trial left it (not for an unreachable
    grasp, which builds none): what a sequence of grasps in one world needs."""
    from pipeline.sim.robot import YumiInWorld

    config = config or TrialConfig()
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    executed = perturb(grasp, rng, config)
    result = TrialResult("unreachable", target=objects[target].name if target is not None else None, seed=seed)
    path, why = plan_path(ik, executed, config, rng)
    if path is None:
        result.detail = why
        result.wall_seconds = time.perf_counter() - started
        return result
    result.arm, result.ik_position_error = path.arm, path.worst_error
    arm = path.arm
    with World(objects, table_friction, urdf, sim) as world:
        robot = YumiInWorld(world)
        _wait(world, robot, config.settle_seconds, recorder, log_every)
        start_height = [world.com_height(k) for k in range(len(objects))]
        robot.set_arm(arm, path.approach[0])
        if executed.opening is not None:
            robot.set_fingers(arm, float(np.clip(executed.opening / 2, 0.0, T.FINGER_TRAVEL)))
        world.pb.performCollisionDetection(physicsClientId=world.cid)
        allowed = robot.finger_links
        link_names = {v: k for k, v in world.link.items()}

        def name(body: int) -> str:
            return "table" if body == world.table else objects[world.bodies.index(body)].name

        def clear() -> bool:
            for link, body in world.robot_contacts():
                is_target = target is not None and body == world.bodies[target]
                if body == world.robot or (is_target and link in allowed):
                    continue
                result.collided_with = name(body)
                result.detail = f"its {link_names[link]} touched {result.collided_with}"
                return False
            return True

        if not clear():
            result.outcome, result.detail = "collided", f"at the pre-grasp: {result.detail}"
        elif not _follow(world, robot, arm, path.approach, config.pregrasp_distance / config.approach_speed, clear,
                         recorder, log_every):
            result.outcome, result.detail = "collided", f"on the approach: {result.detail}"
        elif np.linalg.norm(robot.tool_pose(arm)[:3, 3] - executed.centre) > config.track_tolerance:
            result.outcome, result.detail = "collided", "the approach was stopped short"
        else:
            robot.close_fingers(arm, 0.0, T.FINGER_FORCE)
            _wait(world, robot, config.close_seconds, recorder, log_every)
            result.opening_after_close = robot.opening(arm)
            fr, fl = robot.fingers[arm]
            held = [k for k, b in enumerate(world.bodies) if world.contact_count(fr, b) and world.contact_count(fl, b)]
            if not held:
                result.outcome = "missed"
                result.detail = "nothing between the fingers once closed"
            else:
                k = target if target in held else held[0]
                result.held = objects[k].name
                _follow(world, robot, arm, path.lift, config.lift_height / config.lift_speed, None, recorder, log_every)
                _wait(world, robot, config.hold_seconds, recorder, log_every)
                result.finger_contacts = {side: world.contact_count(f, world.bodies[k]) for side, f in (("r", fr), ("l", fl))}
                result.lift_height = world.com_height(k) - start_height[k]
                both = all(result.finger_contacts.values())
                result.outcome = "lifted" if both and result.lift_height >= config.success_height else "slipped"
        if result.outcome in ("missed", "collided") and target is not None:
            result.lift_height = world.com_height(target) - start_height[target]
        result.sim_seconds = world.time
        if after is not None:
            after(world, result)
    result.wall_seconds = time.perf_counter() - started
    return result
