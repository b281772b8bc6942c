"""A scripted PushT expert (gym-pusht, LeRobot's `--env.type=pusht`): the project's own PushT demonstrations.

The block is quasi-static (the env's space damping is 0: it stops when the pusher stops), so a push's effect
can be predicted by running it in the env's own physics and undoing it. The expert repeats two skills:

    approach  go around the block (outside its circumscribed circle plus the pusher's radius) to a point just
              off the block's side, then in to it, at most `max_step` pixels a step;
    push      move along the side's inward normal by one of `push_lengths`.

Before each push it tries every candidate (contact points along the T's sides x push lengths), each in the
env's physics from the current state, and keeps the one that leaves the block nearest its goal pose (pixels
+ `angle_weight` x radians); it stops when no push improves the pose or coverage passes the env's success
threshold. The demos therefore alternate approach and push segments, with the push side and length as the
skill's content: a dataset whose skill structure is known without labels in the env.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AGENT_RADIUS = 15.0
BLOCK_RADIUS = 100.0  # > the T's farthest vertex from its centre of gravity (~95 px)


@dataclass(frozen=True)
class ExpertSettings:
    push_lengths: tuple[float, ...] = (8.0, 20.0, 40.0, 80.0)
    push_angles: tuple[float, ...] = (-0.5, 0.0, 0.5)  # radians off the inward normal
    contacts_per_side: int = 4
    angle_weight: float = 60.0  # pixels a radian of orientation error is worth
    max_step: float = 25.0  # pixels the commanded target moves a step
    clearance: float = 8.0  # gap between pusher and block before a push


def _pose_cost(block_pose: np.ndarray, goal: np.ndarray, angle_weight: float) -> float:
    dtheta = (block_pose[2] - goal[2] + np.pi) % (2 * np.pi) - np.pi
    return float(np.hypot(*(block_pose[:2] - goal[:2])) + angle_weight * abs(dtheta))


def _contacts(env, per_side: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(point on the block's boundary, outward unit normal) in world coordinates, `per_side` along each side of
    both rectangles that is not inside the other one."""
    block = env.block
    out = []
    for shape in env._block_shapes:
        verts = [np.asarray(block.local_to_world(v)) for v in shape.get_vertices()]
        centre = np.mean(verts, 0)
        for a, b in zip(verts, verts[1:] + verts[:1]):
            edge = b - a
            normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)
            if normal @ (a - centre) < 0:
                normal = -normal
            for f in (np.arange(per_side) + 0.5) / per_side:
                point = a + f * edge
                probe = point + normal * (AGENT_RADIUS + 1)
                if not any(s.point_query(tuple(probe)).distance < AGENT_RADIUS for s in env._block_shapes):
                    out.append((point, normal))
    return out


class _Snapshot:
    """The bodies' state, to run a candidate push in the env's physics and put everything back. Restoring also
    drops the space's cached contacts (pymunk warm-starts each contact from the last step's impulse), so that
    every run from a snapshot, the candidates' and the executed one, follows the same physics."""

    def __init__(self, env):
        self.env = env
        self.agent = (tuple(env.agent.position), tuple(env.agent.velocity))
        b = env.block
        self.block = (b.angle, tuple(b.position), tuple(b.velocity), b.angular_velocity)

    def restore(self) -> None:
        env = self.env
        bodies = [env.agent, env.block]
        shapes = [s for body in bodies for s in body.shapes]
        env.space.remove(*bodies, *shapes)
        env.agent.position, env.agent.velocity = self.agent
        b = env.block
        # The angle first: pymunk turns the body about its centre of gravity, which moves `position` when set after.
        b.angle, b.position, b.velocity, b.angular_velocity = self.block
        env.space.add(*bodies, *shapes)


def _push_targets(point: np.ndarray, normal: np.ndarray, length: float, max_step: float) -> list[np.ndarray]:
    start = point + normal * (AGENT_RADIUS + 1)
    n = max(1, int(np.ceil((length + AGENT_RADIUS) / max_step)))
    return [start - normal * (length + AGENT_RADIUS) * (i + 1) / n for i in range(n)] + [start - normal * length]


def _approach_targets(env, point: np.ndarray, normal: np.ndarray, s: ExpertSettings) -> list[np.ndarray]:
    """Waypoints from the pusher to just off `point`: out to the clear circle, around it, then in."""
    centre = np.asarray(env.block.position)
    agent = np.asarray(env.agent.position)
    goal = point + normal * (AGENT_RADIUS + s.clearance)
    radius = BLOCK_RADIUS + AGENT_RADIUS
    way = []
    a0 = np.arctan2(*(agent - centre)[::-1])
    a1 = np.arctan2(*(goal - centre)[::-1])
    blocked = np.linalg.norm(agent - centre) < radius or _segment_hits_block(env, agent, goal)
    if blocked:
        turn = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
        for k in range(int(np.ceil(abs(turn) / 0.4)) + 1):
            a = a0 + turn * k / max(1, int(np.ceil(abs(turn) / 0.4)))
            way.append(np.clip(centre + radius * np.array([np.cos(a), np.sin(a)]), 20, 492))
    way.append(goal)
    return _resample(agent, way, s.max_step)


def _segment_hits_block(env, a: np.ndarray, b: np.ndarray) -> bool:
    return any(s.segment_query(tuple(a), tuple(b), AGENT_RADIUS).shape is not None for s in env._block_shapes)


def _resample(start: np.ndarray, way: list[np.ndarray], max_step: float) -> list[np.ndarray]:
    out, here = [], start
    for w in way:
        n = max(1, int(np.ceil(np.linalg.norm(w - here) / max_step)))
        out += [here + (w - here) * (i + 1) / n for i in range(n)]
        here = w
    return out


def _run(env, targets: list[np.ndarray]):
    info = None
    for t in targets:
        _, _, _, _, info = env.step(np.asarray(t, np.float32))
    return info


def choose_push(env, s: ExpertSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """The candidate push (contact point, side normal, push direction, length) whose approach and push, run in the env's physics
    from the current state, leave the block nearest its goal pose; None when none beats standing still."""
    goal = np.asarray(env.goal_pose, float)
    best, best_cost = None, _pose_cost(np.r_[env.block.position, env.block.angle], goal, s.angle_weight)
    start = _Snapshot(env)
    for point, normal in _contacts(env, s.contacts_per_side):
        for t in _approach_targets(env, point, normal, s):
            acceleration_step(env, t)
        approached = _Snapshot(env)
        for angle in s.push_angles:
            c, si = np.cos(angle), np.sin(angle)
            direction = np.array([c * normal[0] - si * normal[1], si * normal[0] + c * normal[1]])
            for length in s.push_lengths:
                for t in _push_targets(point, direction, length, s.max_step):
                    acceleration_step(env, t)
                cost = _pose_cost(np.r_[env.block.position, env.block.angle], goal, s.angle_weight)
                approached.restore()
                if cost < best_cost - 0.5:
                    best, best_cost = (point, normal, direction, length), cost
        start.restore()
    return best


def acceleration_step(env, target: np.ndarray) -> None:
    """One control step of the env's PD pusher and physics, without its observation or coverage (fast)."""
    n_steps = int(1 / (env.dt * env.control_hz))
    target = np.asarray(target, np.float32).astype(float)  # as env.step receives it
    for _ in range(n_steps):
        acc = env.k_p * (target - np.asarray(env.agent.position)) - env.k_v * np.asarray(env.agent.velocity)
        env.agent.velocity = tuple(np.asarray(env.agent.velocity) + acc * env.dt)
        env.space.step(env.dt)


APPROACH, PUSH = 0, 1  # the expert's two skills, its ground-truth labels (diagnostics only)


def expert_actions(env, s: ExpertSettings = ExpertSettings(), max_steps: int = 300):
    """Drive the env (reset by the caller) with the expert: yields (action, skill, info) per step, skill
    APPROACH or PUSH; stops at success, at `max_steps`, or when no push brings the block nearer its goal."""
    steps = 0
    while steps < max_steps:
        push = choose_push(env, s)
        if push is None:
            return
        point, normal, direction, length = push
        _Snapshot(env).restore()  # the same cache-free start the candidate ran from
        approach = _approach_targets(env, point, normal, s)
        pushing = _push_targets(point, direction, length, s.max_step)
        for skill, target in [(APPROACH, t) for t in approach] + [(PUSH, t) for t in pushing]:
            action = np.asarray(target, np.float32)
            _, _, terminated, _, info = env.step(action)
            steps += 1
            yield action, skill, info
            if terminated or steps >= max_steps:
                return
