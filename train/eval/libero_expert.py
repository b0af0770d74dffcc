"""A scripted expert for LIBERO's pick-and-place tasks, driven by the simulator's object poses through
LIBERO's own controller (robosuite's OSC_POSE, end-effector deltas scaled to 5 cm and 0.5 rad a step).

Each stage of a plan is one of:
- `pick`: approach above the object, descend, close, lift, carry above the goal, descend, open, retreat
  (a BDDL goal `On`/`In` an object or a region); with `regrasp`, the hand opens mid-carry over the
  object's start, lets it drop, and grasps it again before carrying on;
- `press`: close the hand on nothing, come down on a fixture's top until the fingers touch it, come up.

The expert reads only the simulator's state (body poses, geom extents), never the images, so a plan can be
run blind (`libero_env.step(observe=False)`) to measure its success rate, and rendered to write episodes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

OPEN, CLOSED = -1.0, 1.0
POS_SCALE = 0.05  # OSC_POSE's output_max for position: an action of 1 moves the goal 5 cm
CLEAR = 0.12  # height above an object's top at which the hand travels
REACHED = 0.012  # a waypoint is reached within this distance (m)
WIDE = 0.07  # objects wider than this (m, across the fingers) are grasped by the rim
RIM = 0.012  # how far inside its outer edge a rim is taken


@dataclass(frozen=True)
class Stage:
    """One stage of a plan: `kind` pick (move `obj` onto/into `goal`) or press (touch `obj` with the hand
    closed on nothing). `goal` is a region site or an object/fixture name."""

    kind: str
    obj: str
    goal: str | None = None
    regrasp: bool = False


def goal_stages(parsed: dict, names: list[str]) -> list[Stage] | None:
    """A pick stage per `On`/`In` predicate of a BDDL goal; None when the goal has any other predicate."""
    out = []
    for pred in parsed["goal_state"]:
        if pred[0].lower() not in ("on", "in") or len(pred) != 3 or pred[1] not in names:
            return None
        out.append(Stage("pick", pred[1], pred[2]))
    return out or None


class Scene:
    """Poses and extents read from a LIBERO problem env (`OffScreenRenderEnv.env`)."""

    def __init__(self, inner: Any):
        self.env = inner
        self.sim = inner.sim

    def eef(self) -> np.ndarray:
        return np.array(self.sim.data.site_xpos[self.env.robots[0].eef_site_id], np.float64)

    def fingers(self) -> float:
        """Finger opening (m): the two finger joints' sum of magnitudes (LIBERO's state dims 6, 7)."""
        q = self.sim.data.qpos[self.env.robots[0]._ref_gripper_joint_pos_indexes]
        return float(np.abs(q).sum())

    def model_of(self, name: str) -> Any:
        return self.env.objects_dict.get(name) or self.env.fixtures_dict.get(name)

    def geoms(self, name: str) -> list[int]:
        """Geom ids of an object's or fixture's bodies (its whole subtree)."""
        m = self.sim.model._model
        root = self.env.obj_body_id[name]
        bodies = {root}
        for b in range(m.nbody):
            p = b
            while p > 0 and p not in bodies:
                p = int(m.body_parentid[p])
            if p in bodies:
                bodies.add(b)
        return [g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in bodies]

    def extent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned box (lo, hi) of an object's collision geoms (all geoms when it has none)."""
        m, d = self.sim.model._model, self.sim.data._data
        ids = self.geoms(name)
        coll = [g for g in ids if m.geom_contype[g] or m.geom_conaffinity[g]]
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in coll or ids:
            c, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            rot = d.geom_xmat[g].reshape(3, 3)
            center = d.geom_xpos[g] + rot @ c
            ext = np.abs(rot) @ half
            lo, hi = np.minimum(lo, center - ext), np.maximum(hi, center + ext)
        return lo, hi

    def goal_point(self, goal: str) -> tuple[np.ndarray, float]:
        """(x, y, z of the surface to place on, xy radius of the region)."""
        sites = self.env.object_sites_dict
        if goal in sites and goal not in self.env.obj_body_id:
            site = sites[goal]
            p = np.array(self.sim.data.site_xpos[self.sim.model.site_name2id(site.name)], np.float64)
            size = getattr(site, "size", None)
            radius = float(min(size[:2])) if size is not None and len(size) >= 2 else 0.03
            owner = owner_of(goal, list(self.env.obj_body_id))
            if owner is not None:
                lo, hi = self.extent(owner)
                p[2] = max(p[2], hi[2] - 0.02) if "contain" in goal else max(p[2], hi[2])
            return p, radius
        lo, hi = self.extent(goal)
        return np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]]), float(min(hi[:2] - lo[:2]) / 2)

    def contacts(self, geoms_a: set[int]) -> set[int]:
        """Geoms touching any geom of `geoms_a`."""
        d = self.sim.data._data
        out = set()
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in geoms_a and g2 not in geoms_a:
                out.add(g2)
            elif g2 in geoms_a and g1 not in geoms_a:
                out.add(g1)
        return out


def owner_of(region: str, names: list[str]) -> str | None:
    """The object or fixture a region (or the object itself) belongs to."""
    return max((n for n in names if region == n or region.startswith(n + "_")), key=len, default=None)


class Expert:
    """A closed-loop scripted policy over a plan of stages: `actions()` yields each step's 7-D action and
    reads the scene after the caller has stepped the env."""

    def __init__(self, scene: Scene, plan: list[Stage], seed: int = 0):
        self.scene, self.plan = scene, plan
        self.rng = np.random.default_rng(seed)
        self.grip = OPEN
        self.stage_index = -1  # which stage the expert works on (the truth's windows come from contacts)

    def _move(self, target: np.ndarray, grip: float, max_steps: int = 80, tol: float = REACHED):
        for _ in range(max_steps):
            err = target - self.scene.eef()
            if np.linalg.norm(err) < tol:
                return
            a = np.zeros(7, np.float32)
            a[:3] = np.clip(err / POS_SCALE * 1.5, -1.0, 1.0)
            a[6] = grip
            yield a

    def _hold(self, grip: float, steps: int):
        for _ in range(steps):
            a = np.zeros(7, np.float32)
            a[6] = grip
            yield a

    def actions(self) -> Iterator[np.ndarray]:
        for k, stage in enumerate(self.plan):
            self.stage_index = k
            yield from self._pick(stage) if stage.kind == "pick" else self._press(stage)
        yield from self._hold(OPEN, 5)

    def _grasp_point(self, name: str) -> np.ndarray:
        """Where the fingers close: across the middle of an object that fits between them (they close
        along the world's y axis), else across its rim on the far side in y (a bowl)."""
        lo, hi = self.scene.extent(name)
        height = hi[2] - lo[2]
        x, y = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
        if hi[1] - lo[1] > WIDE:
            return np.array([x, hi[1] - RIM, hi[2] - min(0.02, 0.5 * height)])
        z = hi[2] - min(0.03, 0.5 * height) if height > 0.05 else lo[2] + 0.5 * height
        return np.array([x, y, z])

    def _pick_up(self, name: str, top: float):
        g = self._grasp_point(name)
        above = np.array([g[0], g[1], max(top, g[2]) + CLEAR])
        here = self.scene.eef()
        if here[2] < above[2] - 0.02:
            yield from self._move(np.array([here[0], here[1], above[2]]), OPEN, 30, 0.03)
        yield from self._move(above, OPEN, 80, 0.02)
        g = self._grasp_point(name)
        yield from self._move(np.array([g[0], g[1], g[2] + 0.04]), OPEN, 40)
        yield from self._move(g, OPEN, 30, 0.008)
        yield from self._hold(CLOSED, 12)

    def _pick(self, stage: Stage):
        lo, hi = self.scene.extent(stage.obj)
        yield from self._pick_up(stage.obj, hi[2])
        offset = self.scene.eef() - 0.5 * np.add(*self.scene.extent(stage.obj))
        start = self.scene.eef().copy()
        lift = max(hi[2], self.scene.goal_point(stage.goal)[0][2]) + CLEAR
        yield from self._move(np.array([start[0], start[1], lift]), CLOSED, 40, 0.02)
        if stage.regrasp:
            # A slip: the hand opens low over the start, the object drops back, and is grasped again.
            yield from self._move(np.array([start[0], start[1], start[2] + 0.04]), CLOSED, 30, 0.01)
            yield from self._hold(OPEN, 10)
            yield from self._move(np.array([start[0], start[1], start[2] + 0.10]), OPEN, 30, 0.02)
            lo, hi = self.scene.extent(stage.obj)
            yield from self._pick_up(stage.obj, hi[2])
            offset = self.scene.eef() - 0.5 * np.add(*self.scene.extent(stage.obj))
            here = self.scene.eef()
            yield from self._move(np.array([here[0], here[1], lift]), CLOSED, 40, 0.02)
        goal, _ = self.scene.goal_point(stage.goal)
        lo, hi = self.scene.extent(stage.obj)
        below = self.scene.eef()[2] - lo[2]  # hand height above the object's bottom
        over = np.array([goal[0] + offset[0], goal[1] + offset[1], lift])
        yield from self._move(over, CLOSED, 100, 0.015)
        yield from self._move(np.array([over[0], over[1], goal[2] + below + 0.03]), CLOSED, 60, 0.012)
        yield from self._hold(OPEN, 10)
        here = self.scene.eef()
        yield from self._move(np.array([here[0], here[1], here[2] + 0.10]), OPEN, 30, 0.02)

    def _press(self, stage: Stage):
        lo, hi = self.scene.extent(stage.obj)
        here = self.scene.eef()
        target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])
        if stage.obj in self.scene.env.objects_dict:  # an object (what may lie in it aside): its rim
            target[0] = lo[0] + RIM
        yield from self._move(np.array([here[0], here[1], max(here[2], hi[2] + 0.10)]), OPEN, 30, 0.03)
        yield from self._move(target + [0, 0, 0.10], CLOSED, 80, 0.02)
        yield from self._hold(CLOSED, 8)
        # Down until the closed fingers touch the fixture (the controller pushes a little past it).
        yield from self._move(target - [0, 0, 0.02], CLOSED, 40, 0.01)
        yield from self._hold(CLOSED, 4)
        yield from self._move(target + [0, 0, 0.12], CLOSED, 40, 0.02)
        yield from self._hold(OPEN, 6)
