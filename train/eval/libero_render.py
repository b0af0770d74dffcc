"""Rendering only what is used, in one robosuite env: the render context kept across hard resets
(`RenderContextKeeper`) and the cameras rendered only for the observations that are read (`CameraGate`).
Neither changes a pixel that is used or the physics; `libero_env.make_task_env` installs both.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator
from typing import Any

import numpy as np

# Model fields that differ between the model a render context was made for and the next compile of the same
# scene, and that MuJoCo's render context is not made from: body placements (LIBERO's hard reset moves some
# bodies), the polygon normals that collision uses (the compiler orders them differently), and site colours
# (robosuite's reset hides its sites by editing `site_rgba` after the context is made; the scene reads them
# at each render). Every other field must be equal.
RENDER_CONTEXT_IGNORES = frozenset({"body_pos", "body_quat", "mesh_polynormal", "site_rgba"})


class RenderContextKeeper:
    """Keeps the render context of a robosuite env across its hard resets while the model stays the same.

    robosuite's hard reset (LIBERO's default, and lerobot's) recompiles the scene into a new model and then
    makes a new offscreen render context for it: a GL context, every texture uploaded with its mipmaps
    (189 MB of them for libero_spatial), every mesh made into display lists, and Mesa's llvmpipe compiling
    its shaders again: 1.3 s of a 5.3 s reset of libero_spatial task 0 on this 2-core CPU. The context is built
    from the model's textures, meshes, height fields, skins, planes, materials and visual settings only
    (`mjr_makeContext`), so when the new model equals the old one in everything but
    `RENDER_CONTEXT_IGNORES`, the old context is bound to the new simulation instead: the same pixels, and
    the physics is untouched (the model, data and reset are robosuite's own). Otherwise a new one is made,
    as robosuite does. Installed on this env instance only: wraps its `_destroy_sim`, `_initialize_sim` and
    `close`."""

    def __init__(self, rs_env: Any) -> None:
        self.env = rs_env
        self.kept: Any = None
        self.reused = self.remade = 0
        rs_env._destroy_sim = self._destroy_sim
        rs_env._initialize_sim = self._initialize_sim
        rs_env.close = self._close

    def _destroy_sim(self) -> None:
        sim = self.env.sim
        if sim is not None and getattr(sim, "_render_context_offscreen", None) is not None:
            # Detached, so that robosuite's `MjSim.free` does not free it with the old simulation.
            self.kept, sim._render_context_offscreen = sim._render_context_offscreen, None
        type(self.env)._destroy_sim(self.env)

    def _initialize_sim(self, xml_string: str | None = None) -> None:
        type(self.env)._initialize_sim(self.env, xml_string)
        ctx, self.kept = self.kept, None
        if ctx is None:
            return
        ctx.gl_ctx.make_current()
        if same_render_inputs(ctx.model._model, self.env.sim.model._model) and gl_objects_intact(ctx.con):
            _bind_render_context(ctx, self.env.sim)
            self.reused += 1
        else:
            # Freed now, in its own GL context (robosuite's `__del__`); `_reset_internal` then makes a new one,
            # as without the keeper.
            self.remade += 1
            del ctx

    def _close(self) -> None:
        type(self.env).close(self.env)  # calls `_destroy_sim`, which detaches the context into `kept`
        if self.kept is not None:
            self.kept.gl_ctx.make_current()
            self.kept = None


def _bind_render_context(ctx: Any, sim: Any) -> None:
    """What robosuite's `MjRenderContext.__init__` does with a new simulation, less making the GL context
    and the `MjrContext` (kept): the scene, camera, options and perturbation are new, as for a new context."""
    import mujoco

    ctx.gl_ctx.make_current()
    sim.forward()
    sim.add_render_context(ctx)
    ctx.sim, ctx.model, ctx.data = sim, sim.model, sim.data
    ctx.scn = mujoco.MjvScene(sim.model._model, maxgeom=ctx.scn.maxgeom)
    ctx.cam = mujoco.MjvCamera()
    ctx.cam.fixedcamid = 0
    ctx.cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
    ctx.vopt = mujoco.MjvOption()
    ctx.pert = mujoco.MjvPerturb()
    ctx.pert.active = 0
    ctx.pert.select = 0
    ctx.pert.skinselect = -1
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, ctx.con)


def gl_objects_intact(con: Any) -> bool:
    """Whether the GL objects of a `mujoco.MjrContext` (its GL context current) all still exist.

    robosuite frees a render context in whatever GL context is current, not its own: another env in this
    process that hard-resets while this env's context is current deletes the objects of the same numbers
    here. A kept context that lost any of them is not reused."""
    from OpenGL import GL

    if any(not GL.glIsTexture(int(con.texture[i])) for i in range(con.ntexture)):
        return False
    if con.shadowSize and not GL.glIsTexture(con.shadowTex):
        return False
    if con.offFBO and not GL.glIsFramebuffer(con.offFBO):
        return False
    ranges = [
        range(con.baseMesh, con.baseMesh + con.rangeMesh, 2),  # a mesh's list; its convex hull's may be empty
        range(con.basePlane, con.basePlane + con.rangePlane),
        range(con.baseHField, con.baseHField + con.rangeHField),
        range(con.baseBuiltin, con.baseBuiltin + con.rangeBuiltin),
        *(
            range(b + 32, b + 127) for b in (con.baseFontNormal, con.baseFontShadow, con.baseFontBig)
        ),  # printable
    ]
    return all(GL.glIsList(i) for r in ranges for i in r)


def same_render_inputs(old: Any, new: Any) -> bool:
    """Whether two `mujoco.MjModel`s are byte for byte equal in every array, size and visual/statistic
    setting, `RENDER_CONTEXT_IGNORES` aside."""
    for name in _model_fields(old):
        if name in RENDER_CONTEXT_IGNORES:
            continue
        a, b = getattr(old, name), getattr(new, name)
        if isinstance(a, np.ndarray):
            if not _same_bytes(a, b):
                return False
        elif a != b:
            return False
    return all(_same_struct(getattr(old, group), getattr(new, group)) for group in ("vis", "stat"))


_FIELDS: dict[type, tuple[str, ...]] = {}


def _model_fields(model: Any) -> tuple[str, ...]:
    """The model's public array and size fields (`nq`, `tex_data`, ...), listed once per class."""
    cls = type(model)
    if cls not in _FIELDS:
        names = []
        for name in dir(model):
            if name.startswith("_"):
                continue
            try:
                value = getattr(model, name)
            except Exception:  # noqa: BLE001 - properties that need arguments or raise on this model
                continue
            if isinstance(value, (np.ndarray, int, float)) and not isinstance(value, bool):
                names.append(name)
        _FIELDS[cls] = tuple(names)
    return _FIELDS[cls]


def _same_struct(a: Any, b: Any) -> bool:
    """Field-by-field equality of two MuJoCo structs (`vis`, `stat` and their sub-structs)."""
    for name in dir(a):
        if name.startswith("_"):
            continue
        x, y = getattr(a, name), getattr(b, name)
        if callable(x):
            continue
        if isinstance(x, np.ndarray):
            if not _same_bytes(x, y):
                return False
        elif isinstance(x, (int, float, str, bytes)):
            if x != y:
                return False
        elif not _same_struct(x, y):
            return False
    return True


_CHUNK = 1 << 22


def _same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    """Bytewise equality, compared in 4 MB pieces (no whole-array temporary: `tex_data` is hundreds of MB)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    x = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
    y = np.ascontiguousarray(b).reshape(-1).view(np.uint8)
    return all(np.array_equal(x[i : i + _CHUNK], y[i : i + _CHUNK]) for i in range(0, x.size, _CHUNK))


class CameraGate:
    """Render the cameras only for the observations that are used.

    A render of the two 256 px cameras is about 90 % of a simulator step here (0.28 s of 0.31 s with one
    llvmpipe thread), and most renders are thrown away:
    - A hard reset renders both cameras 13 times: once when robosuite sets up each camera's observable (to
      learn its shape), once each when robosuite's reset and LIBERO's `set_init_state` force an observation,
      and once in each of lerobot's 10 settle steps. Only the last settle step's images are returned.
    - The policy is asked every `replan_steps` steps (openpi's 5), so the images of the steps in between are
      read only for a video.
    The camera sensors still run at every one of those points, so robosuite's sampling bookkeeping is
    unchanged, but where the images are not used they return a blank image of the camera's shape instead of
    rendering one. Rendering does not touch the simulation state, and the images that are used are rendered at
    the same points as before: the same pixels (tests/train/eval/test_libero_env.py). A reset that does not
    run the settle steps this expects raises, instead of returning an unrendered image. Installed on one
    robosuite env instance (cameras without depth or segmentation, LIBERO's setting; others always render)."""

    def __init__(self, rs_env: Any) -> None:
        self.env = rs_env
        self.settle = self.blinded = False
        self.wait_steps = self.steps = 0
        self.rendered: set[str] = set()
        self.cameras: set[str] = set()
        self.skipped = 0
        rs_env.camera_gate = self
        rs_env._create_camera_sensors = self._create_camera_sensors
        rs_env.step = self._step

    @contextlib.contextmanager
    def settling(self, wait_steps: int) -> Iterator[None]:
        """Around `LiberoEnv.reset`: render only in the last of its `wait_steps` settle steps."""
        if wait_steps <= 0:  # the reset's images then come from the forced observations: render them all
            yield
            return
        self.settle, self.wait_steps, self.steps, self.rendered = True, wait_steps, 0, set()
        try:
            yield
        finally:
            self.settle = False
        missing = self.cameras - self.rendered
        if self.steps != wait_steps or missing:
            raise RuntimeError(
                f"LiberoEnv.reset ran {self.steps} settle steps (expected {wait_steps}) and did not render "
                f"{sorted(missing)} in the last one: lerobot's reset changed; see CameraGate in {__file__}"
            )

    @contextlib.contextmanager
    def blind(self) -> Iterator[None]:
        """Around a step whose images are not used."""
        self.blinded = True
        try:
            yield
        finally:
            self.blinded = False

    def _step(self, action: Any) -> Any:
        if self.settle:
            self.steps += 1
            if self.steps == self.wait_steps:
                self.rendered = set()
        return type(self.env).step(self.env, action)

    def _skip(self) -> bool:
        return self.blinded or (self.settle and self.steps < self.wait_steps)

    def _create_camera_sensors(self, cam_name, cam_w, cam_h, cam_d, cam_segs, modality="image"):
        sensors, names = type(self.env)._create_camera_sensors(
            self.env, cam_name, cam_w, cam_h, cam_d, cam_segs, modality=modality
        )
        if cam_d or cam_segs is not None:
            return sensors, names
        self.cameras.add(cam_name)
        render = sensors[0]
        blank = np.zeros((cam_h, cam_w, 3), dtype=np.uint8)

        @functools.wraps(render)  # keeps robosuite's `__modality__` mark
        def camera_rgb(obs_cache):
            if self._skip():
                self.skipped += 1
                return blank
            if self.settle:
                self.rendered.add(cam_name)
            return render(obs_cache)

        return [camera_rgb, *sensors[1:]], names
