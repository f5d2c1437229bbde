"""A scripted PushT expert: walk around the T to a contact point, then push.

At each decision the expert tries a fixed set of candidate pushes (a contact
point on the T's outline and a push direction into it) on a private copy of
the world, scores each by how much it shrinks the block's pose error per env
step spent (travel + push), walks there on a collision-free path around the
block and pushes for the number of steps that worked best in simulation.
It reads only the env's exact state snapshot (``env.get_state()``, 10-d) and
returns absolute PD targets; the collector derives relative actions from them.

It is the data source, not the planner under test, so using the simulator
privately is fine. Noise (target jitter, push-direction jitter, random
detours and random segments) makes the data cover misses and recoveries.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import numpy as np

from envs.geometry import AGENT_RADIUS, GOAL_ZONE_POSE, angle_distance
from envs.physics import K_P, K_V, SIM_DT, SIM_STATE_DIM, SUBSTEPS, PushTWorld

try:  # pymunk's C bindings: trial pushes without the per-substep Python wrappers (2x faster)
    from pymunk._chipmunk import lib as _cp
except ImportError:  # pragma: no cover - other pymunk builds
    _cp = None

# The T's two boxes in the block's local frame: (lo_x, lo_y, hi_x, hi_y).
_BOXES = np.array([[-60.0, 0.0, 60.0, 30.0], [-15.0, 30.0, 15.0, 120.0]])
_COG_LOCAL = np.array([0.0, 45.0])
# Convex corners of the T outline with their outward diagonal (local frame): x, y, dx, dy.
_CONVEX_CORNERS = np.array([[-60.0, 0.0, -1.0, -1.0], [60.0, 0.0, 1.0, -1.0], [60.0, 30.0, 1.0, 1.0],
                            [-60.0, 30.0, -1.0, 1.0], [15.0, 120.0, 1.0, 1.0], [-15.0, 120.0, -1.0, 1.0]])
_T_RADIUS = 77.0  # farthest T vertex from the centre of gravity (76.5 px)


def _candidate_table() -> np.ndarray:
    """Candidate pushes in the block frame, (K, 4): contact x, y and outward normal x, y.

    Only contacts whose outward ray is clear of the T for an agent of radius 15 are
    listed (e.g. stem sides below y = 48, crossbar undersides beyond |x| = 30).
    The push direction is minus the normal.
    """
    rows: list[tuple[float, float, float, float]] = []
    for x in (-52.0, -35.0, -17.0, 0.0, 17.0, 35.0, 52.0):  # crossbar top
        rows.append((x, 0.0, 0.0, -1.0))
    for s in (-1.0, 1.0):
        rows.append((60.0 * s, 15.0, s, 0.0))  # crossbar ends
        for x in (38.0, 54.0):  # crossbar undersides
            rows.append((x * s, 30.0, 0.0, 1.0))
        for y in (55.0, 80.0, 105.0):  # stem sides
            rows.append((15.0 * s, y, s, 0.0))
        rows.append((7.0 * s, 120.0, 0.0, 1.0))  # stem bottom, off-centre
        r = math.sqrt(0.5)
        rows.append((60.0 * s, 0.0, r * s, -r))  # outer crossbar corners, diagonal pushes
        rows.append((15.0 * s, 120.0, r * s, r))  # stem bottom corners
    rows.append((0.0, 120.0, 0.0, 1.0))
    return np.array(rows, dtype=np.float64)


CANDIDATES = _candidate_table()


@dataclass(frozen=True)
class ExpertConfig:
    """Expert settings; defaults are the noise-free expert (`wag-plan lab expert-eval`)."""

    max_step_px: float = 25.0  # per-step PD target offset limit (DINO-WM pace, ~0.2 rel std)
    fine_step_px: float = 10.0  # slower pushes once the pose error is small
    fine_error: float = 45.0  # pose error below which the fine speed is also tried
    push_horizon: int = 30  # simulated steps per candidate push (longer pushes: more contact per walk)
    lever_px: float = 60.0  # px per radian in the pose error (20 px ~ pi/9 * 57)
    standoff_px: float = 0.0  # gap between agent and T at the start of a push
    clearance_px: float = 15.0  # agent centre to T distance kept while walking around it
    ring_nodes: int = 16  # waypoints on a circle around the block for path planning
    push_angles: tuple[float, ...] = (0.0,)  # push directions tried, relative to the inward normal (rad)
    follow_face: bool = True  # push direction turns with the block during a push
    pass_px: float = 28.0  # distance at which an intermediate waypoint counts as passed
    arrive_px: float = 6.0  # distance to the standoff point at which the push starts
    travel_weight: float = 6.0  # weight of walking steps against pushing steps in the score
    # Noise (all off by default).
    action_noise_px: float = 0.0  # Gaussian jitter added to every target (px)
    push_angle_noise: float = 0.0  # Gaussian jitter of the push direction (rad)
    detour_prob: float = 0.0  # chance per decision of an extra random waypoint first
    random_segment_prob: float = 0.0  # chance per decision of a random walk instead
    random_segment_steps: tuple[int, int] = (4, 12)
    candidate_dropout: float = 0.0  # chance of ignoring each candidate (suboptimal choices)


# Noisy expert used by `wag-plan collect`.
COLLECT_EXPERT = ExpertConfig(action_noise_px=3.0, push_angle_noise=0.08, detour_prob=0.01,
                              random_segment_prob=0.01, candidate_dropout=0.15)


def pose_error(block: np.ndarray, target: np.ndarray, lever_px: float) -> float:
    """Scalar pose error ||xy - target xy|| + lever * angle distance. block, target: (3,)."""
    d = (block[2] - target[2]) % (2 * math.pi)  # scalar math: this runs for every trial step
    return math.hypot(block[0] - target[0], block[1] - target[1]) + lever_px * min(d, 2 * math.pi - d)


def random_target_pose(rng: np.random.Generator, goal_zone_prob: float) -> np.ndarray:
    """Target block pose (3,): the fixed goal zone with probability ``goal_zone_prob``,
    else uniform with the T well inside the arena."""
    if rng.uniform() < goal_zone_prob:
        return np.array(GOAL_ZONE_POSE, dtype=np.float64)
    return np.array([rng.uniform(128, 384), rng.uniform(128, 384), rng.uniform(-math.pi, math.pi)])


def _rot(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def distance_to_t(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Distance (M,) from world points (M, 2) to the T at pose (x, y, angle); 0 inside."""
    local = (points - pose[:2]) @ _rot(pose[2])  # world -> local: R^T (p - o)
    best = np.full(len(points), np.inf)
    for lo_x, lo_y, hi_x, hi_y in _BOXES:
        dx = np.maximum.reduce([lo_x - local[:, 0], np.zeros(len(local)), local[:, 0] - hi_x])
        dy = np.maximum.reduce([lo_y - local[:, 1], np.zeros(len(local)), local[:, 1] - hi_y])
        best = np.minimum(best, np.hypot(dx, dy))
    return best


def segment_distance_to_t(p0: np.ndarray, p1: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Exact distance (M,) from world segments p0 -> p1 (each (M, 2)) to the T; 0 if they cross it.

    For two disjoint convex shapes the closest pair involves a vertex of one of them,
    so per box it is the min of endpoint-to-box and corner-to-segment distances.
    """
    rot = _rot(pose[2])
    a = (p0 - pose[:2]) @ rot
    b = (p1 - pose[:2]) @ rot
    v = b - a
    vv = np.maximum((v * v).sum(1), 1e-12)
    best = np.minimum(distance_to_t(p0, pose), distance_to_t(p1, pose))
    for lo_x, lo_y, hi_x, hi_y in _BOXES:
        for cx, cy in ((lo_x, lo_y), (lo_x, hi_y), (hi_x, lo_y), (hi_x, hi_y)):
            t = np.clip(((cx - a[:, 0]) * v[:, 0] + (cy - a[:, 1]) * v[:, 1]) / vv, 0.0, 1.0)
            best = np.minimum(best, np.hypot(a[:, 0] + t * v[:, 0] - cx, a[:, 1] + t * v[:, 1] - cy))
        # Liang-Barsky clipping: does the segment enter the box?
        t0, t1 = np.zeros(len(a)), np.ones(len(a))
        ok = np.ones(len(a), dtype=bool)
        for axis, lo, hi in ((0, lo_x, hi_x), (1, lo_y, hi_y)):
            d, s = v[:, axis], a[:, axis]
            flat = np.abs(d) < 1e-12
            ok &= ~(flat & ((s < lo) | (s > hi)))
            with np.errstate(divide="ignore", invalid="ignore"):
                ta, tb = (lo - s) / d, (hi - s) / d
            lo_t = np.where(flat, -np.inf, np.minimum(ta, tb))
            hi_t = np.where(flat, np.inf, np.maximum(ta, tb))
            t0, t1 = np.maximum(t0, lo_t), np.minimum(t1, hi_t)
        best = np.where(ok & (t0 <= t1), 0.0, best)
    return best


class PushExpert:
    """Stateful scripted expert. Call :meth:`reset`, then :meth:`act` once per env step.

    ``act`` takes the env's exact snapshot (10,) and returns the absolute PD target (2,)
    as float32 values (so that replaying the stored float32 targets is exact).
    """

    def __init__(self, config: ExpertConfig, rng: np.random.Generator) -> None:
        self.cfg = config
        self.rng = rng
        self._world = PushTWorld()  # private copy for trial pushes
        # Its contact counter is not needed: clearing the collision types skips the Python
        # post-solve callback (2x faster trial pushes) and leaves the physics unchanged.
        for body in (self._world.agent, self._world.block):
            for shape in body.shapes:
                shape.collision_type = 0
        self.target = np.array(GOAL_ZONE_POSE, dtype=np.float64)
        self._plan: list[tuple[str, object]] = []
        self._planned_block: np.ndarray | None = None
        self.decisions = 0  # number of plans made (diagnostics)
        self.mode = ""  # kind of the last step returned: "wp" (walking), "push" or "rand"

    # --- public -----------------------------------------------------------------
    def reset(self, target_pose: np.ndarray) -> None:
        """Start pursuing ``target_pose`` (x, y, angle) from scratch."""
        self.target = np.asarray(target_pose, dtype=np.float64).copy()
        self._plan = []
        self._planned_block = None

    def error(self, sim_state: np.ndarray) -> float:
        """Current pose error of the block w.r.t. the target (see :func:`pose_error`)."""
        return pose_error(np.asarray(sim_state)[2:5], self.target, self.cfg.lever_px)

    def act(self, sim_state: np.ndarray) -> np.ndarray:
        s = np.asarray(sim_state, dtype=np.float64)
        agent, block = s[0:2], s[2:5]
        # A bumped block invalidates the plan's contact point: replan.
        if self._planned_block is not None and self._plan and self._plan[0][0] == "wp":
            if np.abs(block - self._planned_block).max() > 3.0:
                self._plan = []
        while True:
            if not self._plan:
                self._make_plan(agent, block)
            kind, arg = self._plan[0]
            self.mode = kind
            if kind == "wp":  # walk to a waypoint
                wp = np.asarray(arg)
                delta = wp - agent
                dist = float(np.hypot(*delta))
                # The PD agent slows down exponentially near its target: pass intermediate
                # waypoints early, and stop only close to the last one before a push.
                last = len(self._plan) == 1 or self._plan[1][0] != "wp"
                if dist < (self.cfg.arrive_px if last else self.cfg.pass_px):
                    self._plan.pop(0)
                    continue
                target = agent + delta * min(1.0, self.cfg.max_step_px / dist)
                break
            if kind == "push":  # (direction, speed, remaining steps, block angle at the push start)
                direction, speed, n, angle0 = arg
                angle0 = block[2] if angle0 is None else angle0
                if self.cfg.follow_face:  # keep pushing square to the face as the block turns
                    direction = _rotate(direction, block[2] - angle0)
                target = agent + direction * speed
                if n <= 1:
                    self._plan.pop(0)
                else:
                    self._plan[0] = ("push", (arg[0], speed, n - 1, angle0))
                break
            if kind == "rand":  # (direction, remaining steps): a random walk
                direction, n = arg
                direction = _unit(direction + self.rng.normal(0.0, 0.5, 2))
                target = agent + direction * self.rng.uniform(0.3, 1.0) * self.cfg.max_step_px
                if n > 1:
                    self._plan[0] = ("rand", (direction, n - 1))
                else:
                    self._plan.pop(0)
                break
        if self.cfg.action_noise_px > 0:
            target = target + self.rng.normal(0.0, self.cfg.action_noise_px, 2)
            # Keep the pace limit after the jitter.
            off = target - agent
            n = float(np.hypot(*off))
            if n > self.cfg.max_step_px:
                target = agent + off * (self.cfg.max_step_px / n)
        return target.astype(np.float32)

    # --- planning ---------------------------------------------------------------
    def _make_plan(self, agent: np.ndarray, block: np.ndarray) -> None:
        cfg, rng = self.cfg, self.rng
        self.decisions += 1
        self._planned_block = block.copy()
        if cfg.random_segment_prob > 0 and rng.uniform() < cfg.random_segment_prob:
            lo, hi = cfg.random_segment_steps
            self._plan = [("rand", (_unit(rng.normal(size=2)), int(rng.integers(lo, hi + 1))))]
            return
        best = self._choose_push(agent, block)
        plan: list[tuple[str, object]] = []
        if cfg.detour_prob > 0 and rng.uniform() < cfg.detour_prob:
            plan.append(("wp", np.clip(agent + rng.uniform(-120, 120, 2), 20, 492)))
        if best is None:  # nothing helps from here: wander a little and retry
            self._plan = plan + [("rand", (_unit(rng.normal(size=2)), 5))]
            return
        path, direction, speed, n_steps = best
        plan += [("wp", p) for p in path]
        if cfg.push_angle_noise > 0:
            direction = _rotate(direction, rng.normal(0.0, cfg.push_angle_noise))
        plan.append(("push", (direction, speed, n_steps, None)))
        self._plan = plan

    def _choose_push(self, agent: np.ndarray, block: np.ndarray):
        """Best candidate as (waypoints, push direction (2,), speed, push steps) or None."""
        cfg = self.cfg
        rot = _rot(block[2])
        contacts = CANDIDATES[:, :2] @ rot.T + block[:2]
        normals = CANDIDATES[:, 2:] @ rot.T
        keep = np.ones(len(CANDIDATES), dtype=bool)
        if cfg.candidate_dropout > 0:
            keep = self.rng.uniform(size=len(CANDIDATES)) >= cfg.candidate_dropout
            if not keep.any():
                keep[self.rng.integers(len(keep))] = True
        standoff = contacts + normals * (AGENT_RADIUS + cfg.standoff_px)
        approach = contacts + normals * (AGENT_RADIUS + cfg.clearance_px + 5.0)
        travel, paths = self._travel(agent, block, approach, standoff)

        err0 = pose_error(block, self.target, cfg.lever_px)
        # The PD agent's steady speed is k_p / k_v * offset * 0.1 s = half the target offset per step.
        travel_steps = cfg.travel_weight * (travel / (0.5 * cfg.max_step_px) + 2.0)
        speeds = [cfg.max_step_px] + ([cfg.fine_step_px] if err0 < cfg.fine_error else [])
        best, best_rate = None, 0.0
        world = self._world
        sim = np.zeros(SIM_STATE_DIM)
        sim[2:5] = block
        # Nearest candidates first; a push gains at most err0, so once even that could not beat
        # the best rate per step, no farther candidate can (exact pruning, same choice).
        order = np.flatnonzero(keep & np.isfinite(travel))
        for k in order[np.argsort(travel_steps[order], kind="stable")]:
            if err0 / (travel_steps[k] + 2.0) <= best_rate:
                break
            for angle, speed in itertools.product(cfg.push_angles, speeds):
                direction = _rotate(-normals[k], angle)
                sim[0:2] = standoff[k]
                world.set_sim_state(sim)
                best_err, best_n = err0, 0
                for n in range(1, cfg.push_horizon + 1):
                    p, b = world.agent.position, world.block
                    d = _rotate(direction, b.angle - block[2]) if cfg.follow_face else direction
                    _trial_step(world, p.x + d[0] * speed, p.y + d[1] * speed)
                    e = pose_error((b.position.x, b.position.y, b.angle), self.target, cfg.lever_px)
                    if e < best_err - 1e-6:
                        best_err, best_n = e, n
                    elif e > best_err + cfg.lever_px * 0.5:  # overshooting: the rest cannot win
                        break
                rate = (err0 - best_err) / (travel_steps[k] + best_n + 1.0)
                if best_n > 0 and rate > best_rate:
                    best_rate, best = rate, (paths[k], direction, speed, best_n)
        return best

    def _travel(self, agent: np.ndarray, block: np.ndarray, approach: np.ndarray,
                standoff: np.ndarray) -> tuple[np.ndarray, list[list[np.ndarray]]]:
        """Shortest collision-free walk from the agent to each standoff point via its approach point.

        Visibility graph over the agent, ``ring_nodes`` points on a circle around the
        block and the approach points; segments must stay ``clearance_px`` from the T
        (from the agent's own start, whatever clearance it has now).
        Returns (K,) path lengths (inf if unreachable) and K waypoint lists.
        """
        cfg = self.cfg
        rot = _rot(block[2])
        cog = block[:2] + rot @ _COG_LOCAL
        angles = np.arange(cfg.ring_nodes) * (2 * math.pi / cfg.ring_nodes)
        radius = _T_RADIUS + cfg.clearance_px + 10.0
        ring = cog + radius * np.stack([np.cos(angles), np.sin(angles)], 1)
        # Nodes just off the T's convex corners give short paths that hug the block.
        corners = _CONVEX_CORNERS[:, :2] + _CONVEX_CORNERS[:, 2:] * (cfg.clearance_px + 2.0)
        ring = np.vstack([corners @ rot.T + block[:2], ring])
        # Start clearance: the agent may already be touching the block after a push.
        d_agent = float(distance_to_t(agent[None], block)[0])
        start_clear = min(cfg.clearance_px, d_agent - 1.0)
        start = agent
        n_ring, n_goal = len(ring), len(approach)

        # Ring distances from the agent: Dijkstra on (agent + ring) nodes.
        nodes = np.vstack([start[None], ring])
        ii, jj = np.triu_indices(len(nodes), 1)
        seg_d = segment_distance_to_t(nodes[ii], nodes[jj], block)
        need = np.where(ii == 0, start_clear, cfg.clearance_px)
        length = np.hypot(*(nodes[ii] - nodes[jj]).T)
        w = np.full((len(nodes), len(nodes)), np.inf)
        ok = seg_d >= need
        w[ii[ok], jj[ok]] = length[ok]
        w[jj[ok], ii[ok]] = length[ok]
        dist, prev = _dijkstra(w, 0)

        # Approach points from the agent directly or from any ring node.
        src = nodes  # (1 + n_ring, 2)
        si = np.repeat(np.arange(len(src)), n_goal)
        gi = np.tile(np.arange(n_goal), len(src))
        d_seg = segment_distance_to_t(src[si], approach[gi], block)
        need = np.where(si == 0, start_clear, cfg.clearance_px)
        leg = np.hypot(*(src[si] - approach[gi]).T)
        total = np.where(d_seg >= need, dist[si] + leg, np.inf).reshape(len(src), n_goal)
        via = total.argmin(0)
        # Going straight to the standoff point is fine when that segment itself is clear.
        direct_d = segment_distance_to_t(np.repeat(agent[None], n_goal, 0), standoff, block)
        direct_len = np.hypot(*(standoff - agent).T)
        final_leg = np.hypot(*(standoff - approach).T)
        lengths = np.empty(n_goal)
        paths: list[list[np.ndarray]] = []
        direct_need = min(d_agent - 1.0, cfg.clearance_px, AGENT_RADIUS + cfg.standoff_px - 1.0)
        for g in range(n_goal):
            via_len = total[via[g], g] + final_leg[g]
            if direct_d[g] >= direct_need and direct_len[g] <= via_len:
                lengths[g] = direct_len[g]
                paths.append([standoff[g]])
                continue
            lengths[g] = via_len
            chain: list[np.ndarray] = []
            node = int(via[g])
            while node > 0:
                chain.append(nodes[node])
                node = int(prev[node])
            paths.append(chain[::-1] + [approach[g], standoff[g]])
        return lengths, paths


def _dijkstra(w: np.ndarray, source: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense Dijkstra. w: (n, n) edge lengths (inf = no edge). Returns distances and predecessors."""
    n = len(w)
    dist = np.full(n, np.inf)
    prev = np.full(n, -1)
    dist[source] = 0.0
    done = np.zeros(n, dtype=bool)
    for _ in range(n):
        u = int(np.argmin(np.where(done, np.inf, dist)))
        if not np.isfinite(dist[u]):
            break
        done[u] = True
        alt = dist[u] + w[u]
        better = (alt < dist) & ~done
        dist[better] = alt[better]
        prev[better] = u
    return dist, prev


def _trial_step(world: PushTWorld, tx: float, ty: float) -> None:
    """``world.step_to_target`` with direct C calls: the same float operations in the same
    order (bit-identical results), for the expert's private trial world only."""
    if _cp is None:
        world.step_to_target(tx, ty)
        return
    agent, space = world.agent._body, world.space._space
    for _ in range(SUBSTEPS):
        p, v = _cp.cpBodyGetPosition(agent), _cp.cpBodyGetVelocity(agent)
        vx, vy = v.x, v.y
        ax = K_P * (tx - p.x) + K_V * (0.0 - vx)
        ay = K_P * (ty - p.y) + K_V * (0.0 - vy)
        _cp.cpBodySetVelocity(agent, (vx + ax * SIM_DT, vy + ay * SIM_DT))
        _cp.cpSpaceStep(space, SIM_DT)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(*v))
    return v / n if n > 1e-9 else np.array([1.0, 0.0])


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    return _rot(angle) @ v


@dataclass(frozen=True)
class ExpertEvalResult:
    episodes: int
    success_rate: float
    mean_final_pos_error: float  # px, block position vs target
    mean_final_angle_error: float  # rad
    mean_steps_to_success: float  # over successful episodes (nan if none)
    closer_fraction: float  # share of episodes whose final pose error is below the initial one

    def to_json(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def evaluate_expert(config: ExpertConfig = ExpertConfig(), episodes: int = 50, seed: int = 0,
                    max_steps: int = 300, goal_zone_prob: float = 0.5) -> ExpertEvalResult:
    """Run the expert from random env starts towards random targets; success when the block is within
    20 px and pi/9 of its target pose at any step of ``max_steps`` (the episode then ends)."""
    if episodes < 1 or max_steps < 1:
        raise ValueError(f"expert evaluation needs episodes >= 1 and max_steps >= 1, got {episodes} and {max_steps}")
    from envs import PushTEnv
    from envs.geometry import SUCCESS_ANGLE_RAD, SUCCESS_POS_PX

    successes, pos_err, ang_err, steps, closer = 0, [], [], [], 0
    for ep in range(episodes):
        ss = np.random.SeedSequence([seed, 2, ep])  # stream 2: never a collect episode
        env_ss, expert_ss = ss.spawn(2)
        rng = np.random.default_rng(expert_ss)
        env = PushTEnv(obs_type="state", action_mode="absolute")
        env.reset(seed=int(env_ss.generate_state(1)[0]))
        target = random_target_pose(rng, goal_zone_prob)
        expert = PushExpert(config, rng)
        expert.reset(target)
        err0 = expert.error(env.get_state())
        for t in range(max_steps + 1):
            s = env.get_state()
            dp = float(np.hypot(s[2] - target[0], s[3] - target[1]))
            da = float(angle_distance(s[4], target[2]))
            if dp < SUCCESS_POS_PX and da < SUCCESS_ANGLE_RAD:
                successes += 1
                steps.append(t)
                break
            if t == max_steps:
                break
            env.step_target(expert.act(s).astype(np.float64))  # as the collector executes them
        pos_err.append(dp)
        ang_err.append(da)
        closer += int(expert.error(env.get_state()) < err0)
    return ExpertEvalResult(episodes, successes / episodes, float(np.mean(pos_err)), float(np.mean(ang_err)),
                            float(np.mean(steps)) if steps else float("nan"), float(closer / episodes))
