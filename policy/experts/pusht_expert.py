"""A scripted Push-T expert that plans pushes with a private copy of gym-pusht's physics.

Each decision:
1. lists candidate pushes: contact points every few pixels along the T's outline, each pushed along the
   inward normal or up to 25 degrees off it (the contact is frictionless, so an oblique push slides);
2. ranks them with the instantaneous rigid-body response of a frictionless point push (how fast each push
   reduces the keypoint error: mean distance of the T's 8 corners to the goal's);
3. simulates the best few in a scratch gym-pusht env (its PD controller and pymunk physics, never a copy of
   them) and keeps, per candidate, the push length that leaves the least error;
4. scores them by error removed per step, counting the steps to walk there around the T, and draws one at
   random among the good ones (softmax over the score), so the same state gets different contacts, sides and
   paths in different episodes.
The chosen push is walked to along a collision-free path around the T (a visibility graph around the T grown
by the disk's radius and a margin, through a random via point when that costs little), then executed; the
expert replans when the push ends or when the block moved unexpectedly. Speed, path and push lengths carry
noise drawn from the expert's seed.

Everything is computed from `env.privileged()`, so the expert takes over from any state (DAgger).
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from policy.envs.pusht import (
    AGENT_RADIUS,
    GOAL_POSE,
    OUTLINE,
    WORLD,
    distance_to_t,
    keypoints,
    make_gym_pusht,
    rot,
)

GAP = 3.0  # px between the disk and the edge where a push starts
MARGIN = 8.0  # px of clearance kept from the T while walking around it
EDGE_STEP = 8.0  # px between candidate contact points along an edge
SIM_TOP = 14  # candidates simulated per decision
MAX_PUSH = 24  # steps simulated per candidate
OBLIQUE = (0.0, math.radians(25), -math.radians(25))


def _edges() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate contact points, inward normals and edge ids in the T's own frame."""
    pts, normals, ids = [], [], []
    n_v = len(OUTLINE)
    for i in range(n_v):
        a, b = OUTLINE[i], OUTLINE[(i + 1) % n_v]
        d = b - a
        length = float(np.linalg.norm(d))
        d = d / length
        n = np.array([-d[1], d[0]])
        mid = (a + b) / 2
        if distance_to_t(mid + n * 0.5, np.zeros(2), 0.0)[0] > 0:  # points outward: flip
            n = -n
        k = max(1, int(length // EDGE_STEP))
        for j in range(k):
            s = (j + 0.5) / k
            pts.append(a + d * length * s)
            normals.append(n)
            ids.append(i)
    return np.array(pts), np.array(normals), np.array(ids)


_LOCAL_PTS, _LOCAL_NORMALS, _EDGE_IDS = _edges()
_GOAL_KP = keypoints(GOAL_POSE[:2], GOAL_POSE[2])


def kp_error(pos: np.ndarray, angle: float) -> float:
    return float(np.linalg.norm(keypoints(pos, angle) - _GOAL_KP, axis=1).mean())


@dataclass
class Push:
    p0: np.ndarray  # where the disk starts the push
    direction: np.ndarray  # unit push direction
    speed: float  # px per step the target advances
    steps: int
    edge: int
    contact_local: np.ndarray  # contact point in the T's frame
    gain: float  # predicted reduction of the keypoint error, px


@dataclass
class Plan:
    push: Push
    path: list[np.ndarray]
    carrot: float
    block_pos: np.ndarray
    block_angle: float
    graph: _Graph | None = None
    mode: str = "approach"
    i: int = 0
    stall: int = 0
    origin: np.ndarray = field(default_factory=lambda: np.zeros(2))


class PushTExpert:
    """Scripted, randomised Push-T expert (see the module docstring)."""

    name = "scripted-pusht"

    def __init__(self, seed: int = 0) -> None:
        self._scratch = make_gym_pusht("state")
        self._scratch._get_coverage = lambda: 0.0  # the planner never reads coverage; it costs 0.13 ms a step
        self._scratch.reset(seed=0)
        # nor contact counts: gym-pusht's counting callback builds a contact set per contact per substep
        self._scratch.collision_handeler.post_solve = lambda arbiter, space, data: None
        self._moment = float(self._scratch.block.moment)
        self._mass = float(self._scratch.block.mass)
        self._cog = np.asarray(self._scratch.block.center_of_gravity, float)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.plan: Plan | None = None
        self.temperature = float(self.rng.uniform(0.25, 0.5))
        self.speed_scale = float(self.rng.uniform(0.8, 1.25))
        self.first_contact: tuple[int, np.ndarray] | None = None  # (edge, local point) of the first push
        self.decisions = 0

    # -- acting ----------------------------------------------------------------------------------------
    def act(self, env: Any) -> np.ndarray:
        p = env.privileged()
        agent = p["agent_pos"]
        block, angle = p["block_pos"], float(p["block_angle"][0])
        if p["coverage"][0] > 0.95:
            self.plan = None
            away = agent - (block + rot(angle) @ self._cog)
            away = away / (np.linalg.norm(away) + 1e-9)
            return np.clip(agent + away * 6.0, 0, WORLD).astype(np.float32)
        if not self._plan_valid(agent, block, angle):
            self.plan = self._make_plan(p)
        plan = self.plan
        assert plan is not None
        push = plan.push
        if plan.mode == "approach":
            if np.linalg.norm(agent - push.p0) < 4.0 and np.linalg.norm(p["agent_vel"]) < 80.0:
                plan.mode = "push"
                plan.origin = agent.copy()
            else:
                target = self._follow(agent, plan)
                # not getting anywhere (should not happen; a guard against dead ends): plan afresh
                plan.stall = plan.stall + 1 if np.linalg.norm(p["agent_vel"]) < 5.0 else 0
                return target
        plan.i += 1
        target = plan.origin + push.direction * push.speed * plan.i
        if plan.i >= push.steps:
            self.plan = None
        return np.clip(target, 0, WORLD).astype(np.float32)

    def _plan_valid(self, agent: np.ndarray, block: np.ndarray, angle: float) -> bool:
        plan = self.plan
        if plan is None:
            return False
        if plan.mode == "approach":
            moved = np.linalg.norm(block - plan.block_pos) > 2.0 or abs(angle - plan.block_angle) > 0.03
            return not moved and plan.stall < 6
        # pushing: the disk must still be near the push line
        expect = plan.origin + plan.push.direction * plan.push.speed * plan.i
        return bool(np.linalg.norm(agent - expect) < 25.0)

    def _follow(self, agent: np.ndarray, plan: Plan) -> np.ndarray:
        # carrot on the path, `carrot` px ahead of the disk's projection; waypoints are dropped once passed
        path = plan.path
        # a waypoint is done once reached or passed (the disk is beyond it along the next leg)
        while len(path) > 1 and (
            np.linalg.norm(path[0] - agent) < 4.0 or float((agent - path[0]) @ (path[1] - path[0])) > 0.0
        ):
            path.pop(0)
        carrot = plan.carrot
        while True:
            target = _along(agent, path, carrot)
            # a carrot beyond a corner of the grown T would pull the disk across the T: shorten it
            if carrot <= 8.0 or plan.graph is None or plan.graph.clear(agent, target):
                return np.clip(target, 0, WORLD).astype(np.float32)
            carrot *= 0.7

    # -- planning --------------------------------------------------------------------------------------
    def _make_plan(self, p: dict[str, np.ndarray]) -> Plan:
        agent = p["agent_pos"]
        block, angle = p["block_pos"], float(p["block_angle"][0])
        err0 = kp_error(block, angle)
        self.decisions += 1
        world = _LOCAL_PTS @ rot(angle).T + block
        normals = _LOCAL_NORMALS @ rot(angle).T
        p0_all = world - normals * (AGENT_RADIUS + GAP)
        ok = (distance_to_t(p0_all, block, angle) >= AGENT_RADIUS + GAP - 0.5) & np.all(
            (p0_all > AGENT_RADIUS) & (p0_all < WORLD - AGENT_RADIUS), axis=1
        )
        speed = float(np.clip(err0 * 0.25, 2.0, 9.0) * self.speed_scale)
        cands = self._rank(world, normals, ok, block, angle)
        carrot = float(self.rng.uniform(28.0, 45.0))
        graph = _Graph(block, angle)
        best: list[tuple[float, Push, list[np.ndarray]]] = []
        for idx, direction in cands:
            p0 = p0_all[idx]
            start_here = self._continues(agent, p0, normals[idx])
            path = [agent.copy()] if start_here else graph.path(agent, p0, normals[idx])
            if path is None:
                continue
            start = agent if start_here else p0
            gain, steps = self._simulate(start, direction, speed, block, angle, err0)
            if steps == 0 or gain <= 0.02:
                continue
            travel = _length(path) / (0.5 * carrot) + (0 if start_here else 3)
            rate = gain / (steps + travel)
            push = Push(
                start.copy(), direction, speed, steps, int(_EDGE_IDS[idx]), _LOCAL_PTS[idx].copy(), gain
            )
            best.append((rate, push, path))
        if not best:
            return self._explore(p, graph, carrot)
        rates = np.array([b[0] for b in best])
        top = rates.max()
        keep = rates >= 0.5 * top
        logits = np.where(keep, (rates / top - 1.0) / self.temperature, -np.inf)
        prob = np.exp(logits - logits.max())
        prob /= prob.sum()
        _, push, path = best[int(self.rng.choice(len(best), p=prob))]
        if len(path) > 1:
            path = graph.varied(agent, path, push.p0, self.rng)
        if self.first_contact is None:
            self.first_contact = (push.edge, push.contact_local)
        plan = Plan(
            push, [np.asarray(w, float) for w in path[1:]] or [push.p0], carrot, block.copy(), angle, graph
        )
        if len(path) == 1:  # already behind the contact: push from here
            plan.mode = "push"
            plan.origin = agent.copy()
        return plan

    def _continues(self, agent: np.ndarray, p0: np.ndarray, normal: np.ndarray) -> bool:
        """The disk already sits behind this contact point: push from where it is."""
        rel = agent - p0
        along = float(rel @ normal)
        lateral = float(abs(rel @ np.array([-normal[1], normal[0]])))
        return -2.0 <= along <= GAP + 1.0 and lateral < 4.0

    def _rank(
        self, world: np.ndarray, normals: np.ndarray, ok: np.ndarray, block: np.ndarray, angle: float
    ) -> list[tuple[int, np.ndarray]]:
        """The candidate pushes whose instantaneous effect lowers the keypoint error fastest, best first."""
        kp = keypoints(block, angle)
        err = _GOAL_KP - kp
        unit = err / (np.linalg.norm(err, axis=1, keepdims=True) + 1e-9)
        com = block + rot(angle) @ self._cog
        r = world - com
        out: list[tuple[float, int, np.ndarray]] = []
        for off in OBLIQUE:
            c, s = math.cos(off), math.sin(off)
            dirs = normals @ np.array([[c, s], [-s, c]])
            # frictionless: only the normal component pushes; the impulse along n at r gives a twist
            push_n = (dirs * normals).sum(1)
            cross = r[:, 0] * normals[:, 1] - r[:, 1] * normals[:, 0]
            j = push_n / (1.0 / self._mass + cross**2 / self._moment)
            v = normals / self._mass  # (N, 2) linear part per unit impulse
            w = cross / self._moment  # (N,) angular part
            rel = kp[None] - com  # (1, 8, 2)
            perp = np.stack([-rel[..., 1], rel[..., 0]], -1)  # (1, 8, 2)
            vel = v[:, None, :] + w[:, None, None] * perp  # (N, 8, 2)
            rate = j * (vel * unit[None]).sum(-1).mean(-1)
            for i in np.flatnonzero(ok & (rate > 0)):
                out.append((float(rate[i]), int(i), dirs[i]))
        out.sort(key=lambda t: -t[0])
        picked: list[tuple[int, np.ndarray]] = []
        per_point: dict[int, int] = {}
        for _, i, d in out:
            if per_point.get(i, 0) >= 1:  # one direction per contact point among the simulated ones
                continue
            per_point[i] = per_point.get(i, 0) + 1
            picked.append((i, d))
            if len(picked) >= SIM_TOP:
                break
        return picked

    def _simulate(
        self,
        start: np.ndarray,
        direction: np.ndarray,
        speed: float,
        block: np.ndarray,
        angle: float,
        err0: float,
    ) -> tuple[float, int]:
        """Push from `start` in the scratch env; best (error reduction, steps)."""
        e = self._scratch
        # the block has no velocity to keep (gym-pusht's space damping is 0: bodies stop when not pushed)
        e.agent.position = tuple(start)
        e.agent.velocity = (0.0, 0.0)
        e.block.angle = angle
        e.block.position = tuple(block)
        e.block.velocity = (0.0, 0.0)
        e.block.angular_velocity = 0.0
        best_err, best_k = err0, 0
        for k in range(1, MAX_PUSH + 1):
            e.step(np.asarray(start + direction * speed * k))
            err = kp_error(np.asarray(e.block.position), float(e.block.angle))
            if err < best_err - 1e-6:
                best_err, best_k = err, k
            elif k - best_k >= 4:  # getting worse for a while: stop
                break
        return err0 - best_err, best_k

    def _explore(self, p: dict[str, np.ndarray], graph: _Graph, carrot: float) -> Plan:
        """No push helps (a local minimum): a short random push from a reachable contact."""
        agent = p["agent_pos"]
        block, angle = p["block_pos"], float(p["block_angle"][0])
        world = _LOCAL_PTS @ rot(angle).T + block
        normals = _LOCAL_NORMALS @ rot(angle).T
        order = self.rng.permutation(len(world))
        for idx in order:
            p0 = world[idx] - normals[idx] * (AGENT_RADIUS + GAP)
            if distance_to_t(p0, block, angle)[0] < AGENT_RADIUS + GAP - 0.5 or np.any(p0 < AGENT_RADIUS):
                continue
            if np.any(p0 > WORLD - AGENT_RADIUS):
                continue
            path = graph.path(agent, p0, normals[idx])
            if path is None:
                continue
            push = Push(p0, normals[idx], 4.0, 4, int(_EDGE_IDS[idx]), _LOCAL_PTS[idx].copy(), 0.0)
            return Plan(push, [np.asarray(w, float) for w in path[1:]] or [p0], carrot, block.copy(), angle)
        # boxed in (should not happen): step away from the T
        com = block + rot(angle) @ self._cog
        away = agent - com
        away = away / (np.linalg.norm(away) + 1e-9)
        p0 = np.clip(agent + away * 20, AGENT_RADIUS, WORLD - AGENT_RADIUS)
        push = Push(p0, away, 1.0, 1, -1, np.zeros(2), 0.0)
        return Plan(push, [p0], carrot, block.copy(), angle)


def _along(start: np.ndarray, path: list[np.ndarray], dist: float) -> np.ndarray:
    """The point `dist` px along the polyline start -> path[0] -> ... (its end if shorter)."""
    cur = start
    prev_dir: np.ndarray | None = None
    for w in path:
        d = w - cur
        seg = float(np.linalg.norm(d))
        if seg < 1e-9:
            continue
        d = d / seg
        if prev_dir is not None and float(d @ prev_dir) < 0.0:
            return cur  # a sharp turn: stop the carrot at the corner
        if seg >= dist:
            return cur + d * dist
        dist -= seg
        cur = w
        prev_dir = d
    return np.asarray(path[-1], float)


def _length(path: list[np.ndarray]) -> float:
    return float(
        sum(np.linalg.norm(np.asarray(b) - np.asarray(a)) for a, b in zip(path[:-1], path[1:], strict=False))
    )


class _Graph:
    """Shortest collision-free paths for the disk around the T (visibility graph on the grown T)."""

    def __init__(self, block: np.ndarray, angle: float) -> None:
        from shapely import prepared
        from shapely.geometry import Polygon

        t_poly = Polygon(OUTLINE @ rot(angle).T + block)
        grown = t_poly.buffer(AGENT_RADIUS + MARGIN, quad_segs=2, join_style="round")
        # segments are checked against a slightly smaller shape so that paths may run along the boundary
        self._check = prepared.prep(t_poly.buffer(AGENT_RADIUS + MARGIN - 1.5, quad_segs=2))
        self._near = prepared.prep(t_poly.buffer(AGENT_RADIUS + GAP - 0.75, quad_segs=2))
        self._touch = prepared.prep(t_poly.buffer(AGENT_RADIUS - 0.5, quad_segs=2))
        self._grown = grown
        nodes = np.asarray(grown.exterior.coords)[:-1]
        inside = np.all((nodes > 2.0) & (nodes < WORLD - 2.0), axis=1)
        self.nodes = nodes[inside]
        n = len(self.nodes)
        self.adj = np.full((n, n), np.inf)
        for i in range(n):
            for j in range(i + 1, n):
                if self.free(self.nodes[i], self.nodes[j]):
                    d = float(np.linalg.norm(self.nodes[i] - self.nodes[j]))
                    self.adj[i, j] = self.adj[j, i] = d

    def free(self, a: np.ndarray, b: np.ndarray) -> bool:
        from shapely.geometry import LineString, Point

        if a[0] == b[0] and a[1] == b[1]:
            return not self._check.contains(Point(a))
        return not self._check.intersects(LineString([a, b]))

    def clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        """The disk can slide from a to b without pressing into the T."""
        from shapely.geometry import LineString

        return not self._touch.intersects(LineString([a, b]))

    def _exit(self, point: np.ndarray) -> list[np.ndarray]:
        """From a point inside the grown T, the shortest way out (the disk may be touching the T)."""
        from shapely.geometry import Point

        if not self._check.contains(Point(point)):
            return [point]
        boundary = self._grown.exterior
        q = boundary.interpolate(boundary.project(Point(point)))
        out = np.array([q.x, q.y])
        d = out - point
        out = out + d / (np.linalg.norm(d) + 1e-9) * 1.0
        return [point, out]

    def path(self, start: np.ndarray, goal: np.ndarray, normal: np.ndarray) -> list[np.ndarray] | None:
        """Path from `start` to the push start `goal` (entered along `normal`), or None."""
        from shapely.geometry import LineString

        head = self._exit(np.asarray(start, float))
        # the last leg runs along the push direction from a staging point outside the grown T
        stage = None
        for back in (MARGIN - GAP + 3.0, 14.0, 20.0):
            s = goal - normal * back
            if self.free(s, s) and not self._near.intersects(LineString([s, goal])):
                stage = s
                break
        if stage is None:
            return None
        a = head[-1]
        if self.free(a, stage):
            mid: list[np.ndarray] = []
        else:
            mid_path = self._dijkstra(a, stage)
            if mid_path is None:
                return None
            mid = mid_path
        return [*head, *mid, stage, goal]

    def _dijkstra(self, a: np.ndarray, b: np.ndarray) -> list[np.ndarray] | None:
        n = len(self.nodes)
        da = np.array(
            [np.linalg.norm(self.nodes[i] - a) if self.free(a, self.nodes[i]) else np.inf for i in range(n)]
        )
        db = np.array(
            [np.linalg.norm(self.nodes[i] - b) if self.free(self.nodes[i], b) else np.inf for i in range(n)]
        )
        dist = da.copy()
        prev = np.full(n, -1)
        heap = [(dist[i], i) for i in range(n) if np.isfinite(dist[i])]
        heapq.heapify(heap)
        done = np.zeros(n, bool)
        while heap:
            d, i = heapq.heappop(heap)
            if done[i]:
                continue
            done[i] = True
            for j in np.flatnonzero(np.isfinite(self.adj[i])):
                nd = d + self.adj[i, j]
                if nd < dist[j]:
                    dist[j] = nd
                    prev[j] = i
                    heapq.heappush(heap, (nd, j))
        total = dist + db
        if not np.isfinite(total).any():
            return None
        k = int(np.argmin(total))
        out = []
        while k != -1:
            out.append(self.nodes[k])
            k = int(prev[k])
        return out[::-1]

    def varied(
        self, start: np.ndarray, path: list[np.ndarray], goal: np.ndarray, rng: np.random.Generator
    ) -> list[np.ndarray]:
        """Sometimes route through a random via point near the T, if the detour stays short."""
        if rng.random() < 0.5 or len(self.nodes) == 0:
            return path
        base = _length(path)
        stage = path[-2]
        for _ in range(4):
            via = self.nodes[int(rng.integers(len(self.nodes)))]
            via = via + (via - np.mean(self.nodes, axis=0)) / 60.0 * float(rng.uniform(0.0, 30.0))
            if np.any(via < AGENT_RADIUS) or np.any(via > WORLD - AGENT_RADIUS) or not self.free(via, via):
                continue
            head = self._exit(np.asarray(start, float))
            first = [] if self.free(head[-1], via) else self._dijkstra(head[-1], via)
            second = [] if self.free(via, stage) else self._dijkstra(via, stage)
            if first is None or second is None:
                continue
            cand = [*head, *first, via, *second, stage, goal]
            if _length(cand) <= 1.4 * base + 20.0:
                return cand
        return path
