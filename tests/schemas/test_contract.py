"""Manifest and record validation, JSON Schema export, the store writer's checks and the reader."""

import json

import jsonschema
import numpy as np
import pytest
from typer.testing import CliRunner

from sam3d.cli import app
from sam3d.schemas import codec
from sam3d.schemas.manifest import Manifest, SourceRef, StepRecord, StudentGrid, TeacherSpec, config_hash
from sam3d.schemas.records import EpisodeSubtasks, Subtask
from sam3d.schemas.store import StoreError, StoreReader, StoreWriter


def _manifest(**kw) -> Manifest:
    base = dict(
        package_version="0.1.0",
        source=SourceRef(
            kind="lerobot", path="/data/libero", fingerprint="ab" * 32, dataset_root="/data/libero"
        ),
        fps=10,
        episodes=[0, 1],
        cameras=["observation.images.image", "observation.images.wrist_image"],
        teacher=TeacherSpec(name="sam3d-dinov2-vitl14-reg4", weights_sha256="cd" * 32, block=24, dim=8),
        steps=[
            StepRecord(
                name="detect",
                version="1",
                config={"threshold": 0.35},
                config_hash=config_hash({"threshold": 0.35}),
                model_ids=["IDEA-Research/grounding-dino-base"],
            )
        ],
    )
    base.update(kw)
    return Manifest(**base)


def test_exported_schema_validates_a_sample_manifest(tmp_path):
    result = CliRunner().invoke(app, ["schema", "export", str(tmp_path)])
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(
        f"{n}.schema.json"
        for n in ["manifest", "episode_subtasks", "frame_row", "journal_entry", "subtask_spec"]
    )
    schema = json.loads((tmp_path / "manifest.schema.json").read_text())
    sample = json.loads(_manifest().to_json())
    jsonschema.validate(sample, schema)
    # And the schema is strict: a typo'd key or a wrong type is rejected.
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(sample | {"camerass": []}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(sample | {"fps": "ten"}, schema)


def test_manifest_rejects_inconsistent_fields():
    # Any dataset feature key is a camera key (openpi's `image`, pusht's `observation.image`); not an
    # empty one, nor a repeat.
    assert _manifest(cameras=["image", "wrist_image"]).cameras == ["image", "wrist_image"]
    with pytest.raises(ValueError, match="dataset feature keys"):
        _manifest(cameras=[""])
    with pytest.raises(ValueError, match="duplicate"):
        _manifest(cameras=["image", "image"])
    with pytest.raises(ValueError, match="sorted"):
        _manifest(episodes=[1, 0])
    with pytest.raises(ValueError, match="does not follow"):
        StudentGrid(input_size=224, patch_size=14, grid_h=8, grid_w=8)
    with pytest.raises(ValueError, match="config_hash"):
        StepRecord(name="detect", version="1", config={"threshold": 0.3}, config_hash="0" * 16)


def test_subtasks_must_tile_the_episode():
    sub = [
        Subtask(text="pick up the bowl", target="bowl", start_frame=0, end_frame=4),
        Subtask(text="put it on the plate", target="bowl", destination="plate", start_frame=5, end_frame=9),
    ]
    ep = EpisodeSubtasks(
        episode_index=0, instruction="x", length=10, subtasks=sub, backend="rules", assignment="proportional"
    )
    assert [ep.subtask_of_frame(t) for t in (0, 4, 5, 9)] == [0, 0, 1, 1]
    with pytest.raises(ValueError, match="starts at frame"):
        EpisodeSubtasks(
            episode_index=0,
            instruction="x",
            length=10,
            subtasks=sub[1:],
            backend="rules",
            assignment="proportional",
        )


def _rows(ep, n_frames, cams, rng, n_tok=256):
    rows, toks = [], []
    for t in range(n_frames):
        for cam in cams:
            tm = rng.random(n_tok) < 0.1
            rows.append(
                dict(
                    episode_index=ep,
                    frame_index=t,
                    index=100 * ep + t,
                    camera=cam,
                    subtask_index=0,
                    has_target=bool(tm.any()),
                    box=None,
                    score=None,
                    mask_height=0,
                    mask_width=0,
                    mask_rle=[],
                    token_mask=codec.bitmap_pack(tm),
                )
            )
            toks.append(rng.normal(size=(int(tm.sum()), 8)).astype(np.float32))
    return rows, toks


def _subtasks(ep, n):
    return EpisodeSubtasks(
        episode_index=ep,
        instruction="put the bowl on the plate",
        length=n,
        backend="rules",
        assignment="single",
        subtasks=[
            Subtask(
                text="put the bowl on the plate",
                target="bowl",
                destination="plate",
                start_frame=0,
                end_frame=n - 1,
            )
        ],
    )


@pytest.mark.parametrize("dtype", ["float32", "float16", "int8"])
def test_reader_returns_what_was_written(tmp_path, dtype):
    from sam3d.schemas.manifest import TokenPackSpec

    m = _manifest(token_pack=TokenPackSpec(dtype=dtype, per_token_scale=dtype == "int8"))
    writer = StoreWriter.create(tmp_path, m)
    rng = np.random.default_rng(0)
    written = {}
    for ep in (0, 1):
        rows, toks = _rows(ep, 5, m.cameras, rng)
        writer.write_episode(_subtasks(ep, 5), rows, toks)
        for i, r in enumerate(rows):
            written[(r["index"], r["camera"])] = (codec.bitmap_unpack(r["token_mask"], 256), toks[i])
    reader = StoreReader(tmp_path)
    assert reader.indices.tolist() == [0, 1, 2, 3, 4, 100, 101, 102, 103, 104]
    query = [103, 0, 4]
    mask, tokens = reader.lookup(query)
    assert mask.shape == (3, 2, 256)
    expect = np.concatenate([written[(i, c)][1] for i in query for c in m.cameras])
    tol = {"float32": 0, "float16": 2e-3, "int8": 3e-2}[dtype]
    np.testing.assert_allclose(tokens, expect, atol=tol * np.abs(expect).max() + 1e-7)
    for b, i in enumerate(query):
        for v, c in enumerate(m.cameras):
            np.testing.assert_array_equal(mask[b, v], written[(i, c)][0])
    dense, dmask = reader.dense(query)
    np.testing.assert_array_equal(dense[dmask], tokens)
    assert not dense[~dmask].any()
    with pytest.raises(KeyError, match="global frame index"):
        reader.lookup([7])


def test_writer_refuses_bad_episodes_and_other_settings(tmp_path):
    m = _manifest()
    writer = StoreWriter.create(tmp_path, m)
    rng = np.random.default_rng(1)
    rows, toks = _rows(0, 3, m.cameras, rng)
    with pytest.raises(StoreError, match="order"):
        writer.write_episode(_subtasks(0, 3), rows[1:] + rows[:1], toks[1:] + toks[:1])
    toks_bad = list(toks)
    toks_bad[0] = np.zeros((toks[0].shape[0] + 1, 8), np.float32)
    with pytest.raises(StoreError, match="object cells"):
        writer.write_episode(_subtasks(0, 3), rows, toks_bad)
    with pytest.raises(StoreError, match="not among the manifest"):
        writer.write_episode(_subtasks(7, 3), [dict(r, episode_index=7) for r in rows], toks)
    assert not list(tmp_path.glob("frames/**/*.parquet"))  # nothing half-written
    writer.write_episode(_subtasks(0, 3), rows, toks)
    assert StoreWriter.create(tmp_path, m).done == {0}  # resuming with the same settings continues
    with pytest.raises(StoreError, match="teacher differs"):
        StoreWriter.create(
            tmp_path, _manifest(teacher=TeacherSpec(name="dinov2", weights_sha256="0" * 64, block=24, dim=8))
        )


def test_every_command_explains_every_option():
    """`--help` of the root and of each registered command documents each of its options."""
    import click
    import typer
    from typer.core import TyperGroup, TyperOption  # typer carries its own click: not click.Group/Option

    from sam3d.cli import COMMANDS, LazyGroup

    runner = CliRunner()
    root = runner.invoke(app, ["--help"])
    assert root.exit_code == 0
    for name in COMMANDS:
        assert name in root.output
    group = typer.main.get_command(app)
    assert isinstance(group, LazyGroup)

    def walk(cmd, path):
        yield cmd, path
        if isinstance(cmd, TyperGroup):
            for sub in cmd.list_commands(click.Context(cmd)):
                yield from walk(cmd.get_command(click.Context(cmd), sub), [*path, sub])

    walked = []
    for name in COMMANDS:
        for cmd, path in walk(group.get_command(click.Context(group), name), [name]):
            walked.append(" ".join(path))
            assert cmd.help or cmd.short_help, f"sam3d {' '.join(path)} has no help text"
            for param in cmd.params:
                if isinstance(param, TyperOption) and param.name != "help":
                    assert param.help, f"sam3d {' '.join(path)}: option {param.opts} has no help text"
            out = runner.invoke(app, [*path, "--help"])
            assert out.exit_code == 0, (path, out.output)
    assert {"teacher convert", "ingest convert", "eval libero", "schema export"} <= set(walked)


def test_writer_drops_a_cut_off_journal_line_and_packs_are_reproducible(tmp_path):
    from sam3d.schemas import layout
    from sam3d.schemas.store import pack_metadata
    from sam3d.schemas.verify import verify_store

    m = _manifest()
    rng = np.random.default_rng(3)
    rows, toks = _rows(0, 3, m.cameras, rng)
    StoreWriter.create(tmp_path / "a", m).write_episode(_subtasks(0, 3), rows, toks)
    with open(tmp_path / "a" / layout.JOURNAL, "a") as f:
        f.write('{"event": "started", "epis')  # a kill in the middle of an append
    writer = StoreWriter.create(tmp_path / "a", m)
    rows1, toks1 = _rows(1, 3, m.cameras, rng)
    writer.write_episode(_subtasks(1, 3), rows1, toks1)
    assert verify_store(tmp_path / "a").exit_code == 0
    # The same episode written again elsewhere gives the same bytes (metadata in one sorted key).
    StoreWriter.create(tmp_path / "b", m).write_episode(_subtasks(0, 3), rows, toks)
    rel = layout.episode_path("tokens", 0)
    assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes()
    assert pack_metadata(tmp_path / "a" / rel) == {"dim": "8", "episode_index": "0"}
