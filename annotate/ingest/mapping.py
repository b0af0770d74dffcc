"""The mapping file: which topics of a bag / MCAP are the cameras, state, action and instruction, how the
recording is cut into episodes, and how the streams are synced. TOML, validated by `Mapping`.

    version = 1
    robot_type = "so101"                      # optional, written to the LeRobot dataset

    [[cameras]]                               # one table per camera, in the order the student sees them
    topic = "/camera/front/image_raw"         # sensor_msgs/Image, CompressedImage, foxglove.RawImage, ...
    key = "observation.images.front"          # the LeRobot feature key

    [state]
    topic = "/joint_states"
    field = "position"                        # dotted path to a number array; default by message type
    names = ["shoulder", "elbow"]             # optional: pick/reorder JointState joints by name

    [action]
    topic = "/action"
    fields = ["linear.x", "angular.z"]        # or several scalar/array fields, concatenated

    [instruction]
    topic = "/instruction"                    # std_msgs/String (or a JSON/protobuf field via `field`)
    text = "pick up the cube"                 # used when the topic is absent or silent in an episode

    [episodes]
    split = "marker"                          # "file": one episode per file | "marker" | "gap"
    marker_topic = "/instruction"             # split="marker": each message starts an episode
    gap_s = 1.0                               # split="gap": a silence longer than this on the clock camera

    [sync]
    fps = 30                                  # target clock rate; default: the clock camera's median rate
    clock = "observation.images.front"        # the camera whose timeline is the clock; default: the first
    strategy = "nearest"                      # or "hold": the latest message at or before each tick
    tolerance_s = 0.05                        # default 1/fps; a tick with any stream further off is dropped
    stamps = "auto"                           # "header" | "log" | "auto" (header stamps when valid)
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sam3d.annotate.ingest.base import IngestError


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraMap(_Model):
    topic: str = Field(description="Image topic (raw or compressed).")
    key: str = Field(description="LeRobot feature key, observation.images.<name>.")

    @field_validator("key")
    @classmethod
    def _key(cls, v: str) -> str:
        if not v.startswith("observation.images.") or v == "observation.images.":
            raise ValueError(f"camera key {v!r} must look like 'observation.images.<name>'")
        return v


class VectorMap(_Model):
    topic: str = Field(description="Topic carrying the vector.")
    field: str | None = Field(None, description="Dotted path to a number or number array in the message.")
    fields: list[str] | None = Field(None, description="Several dotted paths, concatenated in order.")
    names: list[str] | None = Field(None, description="Joint names to pick/reorder (JointState) or to label.")

    @model_validator(mode="after")
    def _one_of(self) -> VectorMap:
        if self.field is not None and self.fields is not None:
            raise ValueError("give either `field` or `fields`, not both")
        return self


class InstructionMap(_Model):
    topic: str | None = Field(None, description="Topic with the language instruction (std_msgs/String).")
    field: str | None = Field(None, description="Dotted path to the text; default `data` (or `text`).")
    text: str | None = Field(None, description="Fixed instruction, or fallback when the topic is silent.")

    @model_validator(mode="after")
    def _some(self) -> InstructionMap:
        if self.topic is None and self.text is None:
            raise ValueError("give an instruction `topic`, a fixed `text`, or both")
        return self


class EpisodesMap(_Model):
    split: Literal["file", "marker", "gap"] = "file"
    marker_topic: str | None = None
    gap_s: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _marker(self) -> EpisodesMap:
        if self.split == "marker" and not self.marker_topic:
            raise ValueError("split = 'marker' needs `marker_topic`")
        return self


class SyncMap(_Model):
    fps: int | None = Field(None, gt=0)
    clock: str | None = None
    strategy: Literal["nearest", "hold"] = "nearest"
    tolerance_s: float | None = Field(None, gt=0)
    stamps: Literal["auto", "header", "log"] = "auto"


class Mapping(_Model):
    """A validated mapping file."""

    version: Literal[1] = 1
    robot_type: str | None = None
    cameras: list[CameraMap] = Field(min_length=1)
    state: VectorMap
    action: VectorMap
    instruction: InstructionMap
    episodes: EpisodesMap = EpisodesMap()
    sync: SyncMap = SyncMap()

    @model_validator(mode="after")
    def _consistent(self) -> Mapping:
        keys = [c.key for c in self.cameras]
        if len(set(keys)) != len(keys):
            raise ValueError(f"camera keys repeat: {keys}")
        if self.sync.clock is not None and self.sync.clock not in keys:
            raise ValueError(f"sync.clock {self.sync.clock!r} is not one of the camera keys {keys}")
        return self

    @property
    def clock_key(self) -> str:
        return self.sync.clock or self.cameras[0].key

    def topics(self) -> list[str]:
        """Every topic this mapping reads (the marker topic included)."""
        out = [c.topic for c in self.cameras] + [self.state.topic, self.action.topic]
        if self.instruction.topic:
            out.append(self.instruction.topic)
        if self.episodes.split == "marker" and self.episodes.marker_topic:
            out.append(self.episodes.marker_topic)
        return list(dict.fromkeys(out))


def load_mapping(path: str | Path) -> Mapping:
    """Read and validate a mapping file; every problem is reported with its place in the file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise IngestError("mapping file not found", file=path) from None
    except tomllib.TOMLDecodeError as err:
        raise IngestError(f"mapping file is not valid TOML: {err}", file=path) from None
    return mapping_from_dict(data, source=path)


def mapping_from_dict(data: dict, source: object = None) -> Mapping:
    try:
        return Mapping.model_validate(data)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(str(x) for x in e['loc']) or '(top level)'}: {e['msg']}" for e in err.errors()
        )
        raise IngestError(f"invalid mapping: {problems}", file=source) from None


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def render_mapping(
    mapping: Mapping, header: list[str] | None = None, notes: dict[str, str] | None = None
) -> str:
    """The mapping as commented TOML for a user to edit (`notes`: section -> comment line)."""
    notes = notes or {}
    lines = [f"# {h}" if h else "#" for h in header or []]
    lines += ["", f"version = {mapping.version}"]
    if mapping.robot_type:
        lines.append(f"robot_type = {_toml_value(mapping.robot_type)}")

    def table(name: str, model: BaseModel, array: bool = False) -> None:
        lines.append("")
        if name in notes:
            lines.append(f"# {notes[name]}")
        lines.append(f"[[{name}]]" if array else f"[{name}]")
        for k, v in model.model_dump(exclude_none=True).items():
            lines.append(f"{k} = {_toml_value(v)}")

    for cam in mapping.cameras:
        table("cameras", cam, array=True)
    table("state", mapping.state)
    table("action", mapping.action)
    table("instruction", mapping.instruction)
    table("episodes", mapping.episodes)
    table("sync", mapping.sync)
    return "\n".join(lines) + "\n"
