"""What LIBERO's simulator knows and a camera does not: every object's mask, and when the hand holds or
touches what.

- `InstanceCamera`: MuJoCo's segmentation of a camera, mapped to robosuite's instances
  (`model.geom_ids_to_instances`) and turned into the LIBERO datasets' orientation (the simulator's image
  rotated 180 degrees, `libero_env.dataset_view`).
- `ContactLog`: per step, whether both fingers touch an object (robosuite's `_check_grasp` over the two
  fingers' geoms: a grasp)
  and whether any finger touches a fixture (a press); `windows` turns the runs into a stage's frames.
"""

from __future__ import annotations

from typing import Any

import numpy as np

CAMERA_NAMES = {"agentview": "observation.images.image", "robot0_eye_in_hand": "observation.images.image2"}
MIN_RUN = 2  # steps a contact must last to count (a graze is no grasp)


def goal_targets(parsed: dict, names: list[str]) -> list[str]:
    """Instance names of the objects a BDDL goal is about: each predicate's first argument, a region mapped
    to the longest object or fixture name it starts with."""
    out = []
    for pred in parsed["goal_state"]:
        arg = pred[1]
        owner = max((n for n in names if arg == n or arg.startswith(n + "_")), key=len, default=None)
        if owner is not None and owner not in out:
            out.append(owner)
    return out


class InstanceCamera:
    """Renders robosuite instance labels of a LIBERO env's cameras. Bound to the simulation it was made
    for: make one after each reset (a hard reset builds a new model) and `close` it."""

    def __init__(self, inner: Any, resolution: int):
        import mujoco

        self.inner = inner
        self.renderer = mujoco.Renderer(inner.sim.model._model, resolution, resolution)
        self.renderer.enable_segmentation_rendering()
        self.names = list(inner.model.instances_to_ids)
        lut = {g: self.names.index(i) for g, i in inner.model.geom_ids_to_instances.items()}
        ngeom = inner.sim.model._model.ngeom
        self._lut = np.array([lut.get(g, -1) for g in range(ngeom)] + [-1], np.int64)
        self._geom = int(mujoco.mjtObj.mjOBJ_GEOM)

    def instances(self, camera: str) -> np.ndarray:
        """`H W` indices into `names` (-1: none) in the dataset's orientation."""
        self.renderer.update_scene(self.inner.sim.data._data, camera=camera)
        seg = self.renderer.render()  # H W 2: object id, object type; rows top-first
        ids = np.where(seg[..., 1] == self._geom, seg[..., 0], -1)
        inst = self._lut[np.where(ids < 0, len(self._lut) - 1, ids)]
        # MuJoCo's rows are top-first; robosuite's observations are those upside down (OpenGL rows), and the
        # datasets store robosuite's rotated 180 degrees: together, MuJoCo's image flipped left-right.
        return np.ascontiguousarray(inst[:, ::-1])

    def labels(self, camera: str, objects: list[str]) -> np.ndarray:
        """`H W` uint8: k where `objects[k - 1]` shows, 0 elsewhere."""
        inst = self.instances(camera)
        lut = np.zeros(len(self.names) + 1, np.uint8)
        for k, name in enumerate(objects, start=1):
            lut[self.names.index(name)] = k
        return lut[np.where(inst < 0, len(self.names), inst)]

    def close(self) -> None:
        self.renderer.close()


class ContactLog:
    """Per step: which object both finger pads hold, and whether a finger touches one of `pressable`."""

    def __init__(self, inner: Any, objects: list[str], pressable: list[str]):
        from sam3d.train.eval.libero_expert import Scene

        self.inner, self.scene = inner, Scene(inner)
        self.objects, self.pressable = objects, pressable
        gripper = inner.robots[0].gripper
        self.gripper = gripper
        m = inner.sim.model
        # Both fingers (pads or the finger bodies) on the object is a hold: a mug taken by its rim or
        # handle touches the finger bodies, not always both pads.
        self.finger_groups = [list(gripper.important_geoms[k]) for k in ("left_finger", "right_finger")]
        self.fingers = {m.geom_name2id(g) for group in self.finger_groups for g in group}
        self.fixture_geoms = {n: set(self.scene.geoms(n)) for n in pressable}
        self.held: list[str | None] = []
        self.touch: list[str | None] = []
        self.states: list[np.ndarray] = []  # the frame's 8-D state and the action taken from it
        self.actions: list[np.ndarray] = []

    def record(self) -> None:
        held = next(
            (
                o
                for o in self.objects
                if self.inner._check_grasp(self.finger_groups, self.inner.objects_dict[o])
            ),
            None,
        )
        touched = self.scene.contacts(self.fingers)
        touch = next((n for n, g in self.fixture_geoms.items() if touched & g), None)
        self.held.append(held)
        self.touch.append(touch if held is None else None)

    def runs(self, which: str, name: str) -> list[tuple[int, int]]:
        """(first frame, first frame after) of each run of `name` in the held or touch log, at least
        `MIN_RUN` long."""
        flags = np.array([x == name for x in (self.held if which == "held" else self.touch)], bool)
        out, t = [], 0
        while t < flags.size:
            if flags[t]:
                u = t
                while u < flags.size and flags[u]:
                    u += 1
                if u - t >= MIN_RUN:
                    out.append((t, u))
                t = u
            else:
                t += 1
        return out
