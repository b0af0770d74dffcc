"""CALVIN's truth for `sam3d eval annotate --suite calvin`: what env D knows and a camera does not.

- `InstanceLabels`: PyBullet's segmentation buffer of each camera, rendered with the matrices the camera
  rendered its RGB with (`getCameraImage` with `ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX`: body uid and
  link index per pixel), mapped to the scene's named objects: the three blocks (every link of their bodies)
  and the table's slider, drawer, button and switch (the links their joints move).
- `task_object`: the object a CALVIN task names (its block colour, the drawer, the slider, the switch of
  the light bulb, the button of the LED); stacking tasks name no colour: the highest block.
- `TruthRecorder`: per window, the labels of every frame and the first frame the task oracle
  (`new_playtable_tasks.yaml`, asked as `calvin_chains` asks it) finds the window's task done, from the
  window's start info to the frame's; written beside the split as `schemas.sim_truth`, one stage per window
  (no boundary to count, as for single-stage LIBERO episodes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sam3d.schemas.sim_truth import SimTruth, Stage, write_truth

# The CALVIN reader's camera feature keys (annotate/ingest/calvin.py) -> calvin_env's camera names.
CAMERAS = {"observation.images.rgb_static": "static", "observation.images.rgb_gripper": "gripper"}
BLOCKS = ("block_red", "block_blue", "block_pink")
FIXTURES = {
    "slider": "base__slide",
    "drawer": "base__drawer",
    "button": "base__button",
    "switch": "base__switch",
}
OBJECTS = (*BLOCKS, *FIXTURES)
PHRASES = {
    "block_red": "red block",
    "block_blue": "blue block",
    "block_pink": "pink block",
    "slider": "slider sliding door cabinet",
    "drawer": "drawer",
    "button": "button led",
    "switch": "switch light bulb lightbulb yellow lamp",
}
LINK_BITS = 24  # ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX: uid + ((link + 1) << 24)


def task_object(task: str, info: dict | None = None) -> str:
    """The scene object a CALVIN task names."""
    for block in BLOCKS:
        if block.split("_")[1] in task.split("_"):
            return block
    if "slider" in task:
        return "slider"
    if "drawer" in task:
        return "drawer"
    if "lightbulb" in task:
        return "switch"
    if "led" in task:
        return "button"
    if "block" in task and info is not None:  # stack_block / unstack_block: the highest block
        movable = info["scene_info"]["movable_objects"]
        return max(BLOCKS, key=lambda b: movable[b]["current_pos"][2])
    raise ValueError(f"CALVIN task {task!r} names no object of the scene")


def task_kind(task: str) -> str:
    return "contact" if ("led" in task or "lightbulb" in task) else "grasp"


class InstanceLabels:
    """Renders instance labels (k: `OBJECTS[k - 1]`, 0 none) of env D's cameras."""

    def __init__(self, env: Any):
        import pybullet as p

        self.p = p
        scene = env.scene
        self.cams = {c.name: c for c in env.cameras}
        uids = {o.name: o.uid for o in scene.movable_objects}
        joints = {o.name: (o.uid, o.joint_index) for o in (*scene.doors, *scene.buttons, *scene.switches)}
        self.body = {uids[b]: k for k, b in enumerate(BLOCKS, start=1)}  # every link of a block's body
        self.link = {joints[j]: k for k, j in enumerate(FIXTURES.values(), start=len(BLOCKS) + 1)}

    def render(self, camera: str) -> np.ndarray:
        """`H W` uint8 labels of calvin_env camera `camera` as its last `render` saw the scene."""
        cam = self.cams[camera]
        view = cam.viewMatrix if hasattr(cam, "viewMatrix") else cam.view_matrix
        proj = cam.projectionMatrix if hasattr(cam, "projectionMatrix") else cam.projection_matrix
        _, _, _, _, seg = self.p.getCameraImage(
            width=cam.width,
            height=cam.height,
            viewMatrix=view,
            projectionMatrix=proj,
            flags=self.p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            physicsClientId=cam.cid,
        )
        seg = np.reshape(np.asarray(seg, np.int64), (cam.height, cam.width))
        out = np.zeros(seg.shape, np.uint8)
        valid = seg >= 0
        uid = np.where(valid, seg & ((1 << LINK_BITS) - 1), -1)
        link = np.where(valid, (seg >> LINK_BITS) - 1, -2)
        for body, k in self.body.items():
            out[uid == body] = k
        for (body, j), k in self.link.items():
            out[(uid == body) & (link == j)] = k
        return out


class TruthRecorder:
    """Collects each window's labels and oracle frames while `calvin_rollouts` writes it."""

    def __init__(self, oracle: Any):
        self.oracle = oracle
        self.windows: list[dict] = []

    def begin(self, env: Any, task: str) -> None:
        info = env.get_info()
        self.windows.append(
            {"task": task, "start": info, "object": task_object(task, info), "done": -1, "labels": {}}
        )
        self.labeller = InstanceLabels(env)

    def frame(self, env: Any, t: int) -> None:
        """Frame `t` of the current window, called right after its observation was rendered."""
        w = self.windows[-1]
        for key, cam in CAMERAS.items():
            w["labels"].setdefault(key, []).append(self.labeller.render(cam))
        if w["done"] < 0 and self.oracle.get_task_info_for_set(w["start"], env.get_info(), {w["task"]}):
            w["done"] = t

    def write(self, split: Path, instructions: list[str]) -> None:
        for k, (w, text) in enumerate(zip(self.windows, instructions, strict=True)):
            labels = {key: np.stack(v) for key, v in w["labels"].items()}
            target = w["object"]
            objects = [target, *(o for o in OBJECTS if o != target)]  # ties of phrase_object: the target
            relabel = np.zeros(len(OBJECTS) + 1, np.uint8)
            for i, name in enumerate(OBJECTS, start=1):
                relabel[i] = objects.index(name) + 1
            done = int(w["done"])
            truth = SimTruth(
                episode_index=k,
                source="calvin",
                suite="calvin",
                task_id=k,
                init_state=k,
                instruction=text,
                length=int(next(iter(labels.values())).shape[0]),
                cameras=list(CAMERAS),
                objects=objects,
                phrases={o: PHRASES[o] for o in objects},
                stages=[
                    Stage(kind=task_kind(w["task"]), object=target, goal=w["task"], start=done, end=done)
                ],
                success=done >= 0,
            )
            write_truth(split, truth, {key: relabel[v] for key, v in labels.items()})
