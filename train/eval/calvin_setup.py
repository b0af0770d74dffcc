"""CALVIN's own packages next to lerobot on Python 3.12: the install check, the protocol's pieces, env D.

`calvin_env` (the PyBullet simulator, its hydra configs and assets) and `calvin_agent` (the official chains,
the initial scene states, the task oracle and the instructions) are used unmodified, installed by
`make install-calvin` (docs/calvin.md). Two things about them are handled here rather than by editing them:
- `calvin_agent.evaluation.utils`, which holds `get_env_state_for_initial_condition` and the `temp_seed` that
  `get_sequences` imports, imports the MCIL model (pytorch_lightning) and `pyhash` at module level. Neither
  installs on Python 3.12 with lerobot, and the protocol uses neither but `pyhash.fnv1_32`, which seeds each
  initial state's block shuffle. While that module is imported, stand-ins take the missing modules' names:
  `pyhash.fnv1_32` computed here exactly as pyhash 0.9.3 computes it (the tests hold reference values from
  the real pyhash), and a `MCIL` that refuses to be used. They leave `sys.modules` afterwards.
- env D is composed from `calvin_env`'s own `config_data_collection` (cameras `static_and_gripper`, scene
  `calvin_scene_D_eval`), the env a CALVIN dataset's `validation/.hydra/merged_config.yaml` describes, so no
  dataset is needed. Its `env/play_table_env.yaml` is used when the tree has it; a copy of the file without
  it (a Python `.gitignore`'s `env/` drops it) gets the same node, pinned below.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import sys
import types
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sam3d.errors import UnavailableError
from sam3d.schemas.fileio import atomic_write

CALVIN_ENV_REPO, CALVIN_ENV_COMMIT = (
    "https://github.com/mees/calvin_env",
    "797142c588c21e76717268b7b430958dbd13bf48",
)
CALVIN_REPO, CALVIN_COMMIT = "https://github.com/mees/calvin", "fa03f01f19c65920e18cf37398a9ce859274af76"
NUM_SEQUENCES = 1000
ENV_D_OVERRIDES = ("cameras=static_and_gripper", "scene=calvin_scene_D_eval")
# calvin_env @ 797142c, conf/env/play_table_env.yaml, verbatim.
PLAY_TABLE_ENV = {
    "_target_": "calvin_env.envs.play_table_env.PlayTableSimEnv",
    "_recursive_": False,
    "cameras": "${cameras}",
    "seed": 0,
    "bullet_time_step": 240.0,
    "use_vr": "${use_vr}",
    "show_gui": False,
    "robot_cfg": "${robot}",
    "scene_cfg": "${scene}",
    "use_scene_info": False,
    "use_egl": True,
    "control_freq": 30,
}

INSTALL_HINT = (
    "CALVIN is not on PyPI: `make install-calvin` installs pybullet (built once from source for Python 3.12, "
    "about 11 minutes on 2 cores), calvin_env and calvin_agent into this venv, from CALVIN_SRC (default "
    f"../shared/vendor when it exists) or else from {CALVIN_ENV_REPO} @ {CALVIN_ENV_COMMIT[:7]} and "
    f"{CALVIN_REPO} @ {CALVIN_COMMIT[:7]}; see docs/calvin.md"
)


class CalvinUnavailable(UnavailableError, RuntimeError):
    """CALVIN's simulator or evaluation package is not installed."""


def require_calvin() -> None:
    missing = [m for m in ("calvin_env", "calvin_agent") if importlib.util.find_spec(m) is None]
    if missing:
        raise CalvinUnavailable(f"{' and '.join(missing)} not installed; {INSTALL_HINT}")


class fnv1_32:  # noqa: N801 (pyhash's name)
    """pyhash 0.9.3's `fnv1_32()`: FNV-1, 32 bits, from its default seed 0 (not FNV's offset basis); a `str`
    is hashed as its UTF-16-LE code units (what pyhash does where `Py_UNICODE_WIDE`, i.e. on Linux)."""

    def __init__(self, seed: int = 0):
        self.seed = seed

    def __call__(self, *data: str | bytes) -> int:
        h = self.seed & 0xFFFFFFFF
        for item in data:
            for byte in item.encode("utf-16-le") if isinstance(item, str) else bytes(item):
                h = ((h * 0x01000193) & 0xFFFFFFFF) ^ byte
        return h


class _McilStandIn:
    def __init__(self, *args: Any, **kwargs: Any):
        raise CalvinUnavailable("calvin_agent's MCIL model needs its training stack (pytorch_lightning)")

    load_from_checkpoint = classmethod(lambda cls, *a, **k: cls())


@contextlib.contextmanager
def _stand_ins() -> Iterator[None]:
    """Stand-ins for the modules `calvin_agent.evaluation.utils` imports but the protocol does not use."""
    added: dict[str, types.ModuleType] = {}
    if importlib.util.find_spec("pyhash") is None:
        added["pyhash"] = types.ModuleType("pyhash")
        added["pyhash"].fnv1_32 = fnv1_32  # type: ignore[attr-defined]
    if importlib.util.find_spec("pytorch_lightning") is None:
        added["pytorch_lightning"] = types.ModuleType("pytorch_lightning")
        mcil = types.ModuleType("calvin_agent.models.mcil")
        mcil.MCIL = _McilStandIn  # type: ignore[attr-defined]
        added["calvin_agent.models.mcil"] = mcil
    added = {k: v for k, v in added.items() if k not in sys.modules}
    sys.modules.update(added)
    try:
        yield
    finally:
        for name in added:
            sys.modules.pop(name, None)


def calvin_agent_conf() -> Path:
    import calvin_agent

    return Path(calvin_agent.__file__).resolve().parents[1] / "conf"


def calvin_env_conf() -> Path:
    import calvin_env

    return Path(calvin_env.__file__).resolve().parents[1] / "conf"


@dataclass(frozen=True)
class Protocol:
    """CALVIN's evaluation pieces, as `evaluate_policy.py` loads them."""

    state_for: Any  # get_env_state_for_initial_condition: initial condition -> (robot_obs, scene_obs)
    oracle: Any  # calvin_env.envs.tasks.Tasks from new_playtable_tasks.yaml
    annotations: Any  # new_playtable_validation.yaml: task -> [instruction]

    def instruction(self, task: str) -> str:
        return str(self.annotations[task][0])


def evaluation_utils() -> types.ModuleType:
    require_calvin()
    with _stand_ins():
        import calvin_agent.evaluation.multistep_sequences  # noqa: F401 (imports utils under the stand-ins)
        import calvin_agent.evaluation.utils as utils
    return utils


def load_protocol() -> Protocol:
    import hydra
    from omegaconf import OmegaConf

    utils = evaluation_utils()
    conf = calvin_agent_conf()
    oracle = hydra.utils.instantiate(
        OmegaConf.load(conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml")
    )
    annotations = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
    return Protocol(utils.get_env_state_for_initial_condition, oracle, annotations)


def official_sequences(n: int = NUM_SEQUENCES) -> list[tuple[dict, tuple[str, ...]]]:
    """The first `n` of `get_sequences(1000)`: the official chains (initial condition, 5 subtasks), in order.

    `get_sequences` is deterministic (fixed seeds) but slow: 2 to 7 minutes on 2 cores. Its result is kept
    beside the installed `calvin_agent` (`make install-calvin` computes it), keyed by the sha256 of
    `multistep_sequences.py`; a file whose key differs is recomputed."""
    evaluation_utils()
    import calvin_agent.evaluation.multistep_sequences as ms

    cache, key = sequences_cache()
    if cache.exists():
        stored = json.loads(cache.read_text())
        if stored.get("multistep_sequences_sha256") == key:
            return [(dict(s), tuple(q)) for s, q in stored["sequences"][:n]]
    from sam3d import console

    console.say("computing CALVIN's get_sequences(1000) once (minutes; kept in " + str(cache) + ")")
    seqs = [(dict(state), tuple(str(t) for t in seq)) for state, seq in ms.get_sequences(NUM_SEQUENCES)]
    with contextlib.suppress(OSError):  # a read-only install still evaluates; it recomputes next time
        atomic_write(
            cache,
            json.dumps({"multistep_sequences_sha256": key, "sequences": [[s, list(q)] for s, q in seqs]}),
        )
    return seqs[:n]


def sequences_cache() -> tuple[Path, str]:
    import calvin_agent.evaluation.multistep_sequences as ms

    source = Path(ms.__file__).resolve()
    key = hashlib.sha256(source.read_bytes()).hexdigest()
    return source.parents[3] / f"sam3d-calvin-sequences-{NUM_SEQUENCES}.json", key


def env_config(dataset: Path | None = None):
    """The env node to instantiate: env D from calvin_env's configs, or `dataset`'s validation config."""
    from omegaconf import OmegaConf

    require_calvin()
    if dataset is not None:
        merged = Path(dataset) / "validation" / ".hydra" / "merged_config.yaml"
        if not merged.exists():
            raise FileNotFoundError(f"{merged} not found; pass a CALVIN dataset folder (e.g. task_ABC_D)")
        return OmegaConf.load(merged), f"{merged}"
    import tempfile

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    conf = calvin_env_conf()
    own = (conf / "env" / "play_table_env.yaml").exists()
    GlobalHydra.instance().clear()
    with tempfile.TemporaryDirectory() as extra:
        # The pinned env node, found only where calvin_env's own search path has no env/play_table_env.
        (Path(extra) / "env").mkdir()
        OmegaConf.save(OmegaConf.create(PLAY_TABLE_ENV), Path(extra) / "env" / "play_table_env.yaml")
        with initialize_config_dir(config_dir=str(conf), version_base=None):
            cfg = compose(
                "config_data_collection", overrides=[*ENV_D_OVERRIDES, f"hydra.searchpath=[file://{extra}]"]
            )
    GlobalHydra.instance().clear()
    origin = "conf/env/play_table_env.yaml" if own else PLAY_TABLE_ENV_NOTE
    return cfg, f"calvin_env {conf}: config_data_collection {' '.join(ENV_D_OVERRIDES)}, env {origin}"


PLAY_TABLE_ENV_NOTE = f"play_table_env.yaml of calvin_env @ {CALVIN_ENV_COMMIT[:7]} (absent from this tree)"


def make_env(dataset: Path | None = None) -> CalvinEnv:
    """A `PlayTableSimEnv` made as `calvin_env`'s `get_env` makes it (no GUI, no VR, scene info on)."""
    import hydra

    cfg, _ = env_config(dataset)
    return CalvinEnv(hydra.utils.instantiate(cfg.env, show_gui=False, use_vr=False, use_scene_info=True))


class CalvinEnv:
    """A `PlayTableSimEnv` that is closed once. Its `__del__` closes it again, and PyBullet gives the next
    env the connection id a closed one had: a late `__del__` of an old env would cut the new env's
    connection ("Not connected to physics server")."""

    def __init__(self, env: Any):
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def close(self) -> None:
        if self.env.ownsPhysicsClient:
            self.env.close()
            self.env.ownsPhysicsClient = False
