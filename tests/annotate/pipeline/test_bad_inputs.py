"""Bad input to `sam3d annotate`: each kind gets a clear message naming the file / episode / frame, a
non-zero exit, and leaves the output folder either untouched or a store `sam3d verify` calls complete (0)
or resumable (3), never corrupt (1). docs/annotate.md's bad-input table lists the same kinds."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from pipeline_helpers import annotate, copy_store, verify_code


def failed(code: int, output: str, out: Path, *names: str, expect_code: int = 2) -> None:
    assert code == expect_code, output
    assert "Traceback" not in output, output
    for n in names:
        assert n in output, f"{n!r} not named in: {output}"
    if (out / "manifest.json").exists():
        assert verify_code(out) in (0, 3)
    else:
        assert not out.exists() or not any(out.iterdir()) or not (out / "journal.jsonl").exists()


def copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# 1
def test_dataset_does_not_exist(tmp_path):
    out = tmp_path / "store"
    code, output = annotate(str(tmp_path / "nope"), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, str(tmp_path / "nope"), "no such file or folder")
    assert not out.exists()


# 2
def test_folder_that_is_no_dataset(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("hello")
    out = tmp_path / "store"
    code, output = annotate(str(tmp_path / "junk"), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, str(tmp_path / "junk"), "not a LeRobot v3 dataset")


# 3
def test_lerobot_v2_dataset_names_the_convert_command(tmp_path, small_dataset):
    ds = copy_dataset(small_dataset, tmp_path / "v2")
    info = json.loads((ds / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (ds / "meta/info.json").write_text(json.dumps(info))
    out = tmp_path / "store"
    code, output = annotate(str(ds), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, str(ds), f"sam3d ingest convert {ds} --out DIR")


# 4
def test_hub_repo_id_offline_says_how_to_use_a_local_copy(tmp_path):
    out = tmp_path / "store"
    code, output = annotate("nobody/not-a-dataset", "--out", str(out), "--preset", "tiny")
    failed(code, output, out, "nobody/not-a-dataset", "local")


# 5
@pytest.mark.parametrize("value", ["5:2", "a:b", "1:2:3"])
def test_bad_episode_range(tmp_path, small_dataset, value):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--episodes", value)
    failed(code, output, out, "--episodes", value)
    assert not out.exists()


# 6
def test_episode_range_outside_the_dataset(tmp_path, small_dataset):
    out = tmp_path / "store"
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--episodes", "100:200"
    )
    failed(code, output, out, "--episodes 100:200", str(small_dataset), "0..2")
    assert not out.exists()


# 7
@pytest.mark.parametrize("value", ["2/2", "1", "-1/3", "a/b"])
def test_bad_shard(tmp_path, small_dataset, value):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--shard", value)
    failed(code, output, out, "--shard", "RANK/WORLD")


# 8
def test_out_is_a_file(tmp_path, small_dataset):
    out = tmp_path / "store"
    out.write_text("not a folder")
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny")
    failed(code, output, tmp_path / "absent", str(out), "is a file")
    assert out.read_text() == "not a folder"


# 9
def test_out_is_someone_elses_folder(tmp_path, small_dataset):
    out = tmp_path / "home"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--overwrite")
    failed(code, output, out, str(out), "thesis.tex", "not a feature store")
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


# 10
def test_store_made_with_other_settings(tmp_path, small_dataset, reference_store):
    out = copy_store(reference_store, tmp_path / "store")
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--teacher-mode", "full"
    )
    failed(code, output, out, str(out / "manifest.json"), "teacher differs", "--overwrite")
    assert verify_code(out) == 0


# 11
def test_dataset_changed_since_the_store_was_made(tmp_path, small_dataset, reference_store):
    ds = copy_dataset(small_dataset, tmp_path / "ds")
    out = tmp_path / "store"
    code, output = annotate(str(ds), "--out", str(out), "--preset", "tiny", "--episodes", "0")
    assert code == 0, output
    data = next((ds / "data").rglob("*.parquet"))
    t = pq.read_table(data)
    pq.write_table(t.slice(0, t.num_rows), data, compression="snappy")  # same rows, other bytes
    code, output = annotate(str(ds), "--out", str(out), "--preset", "tiny", "--episodes", "0")
    failed(code, output, out, "source differs", "--overwrite")
    assert verify_code(out) == 0


# 12
def test_unknown_preset_suggests_the_nearest(tmp_path, small_dataset):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiyn")
    failed(code, output, out, "--preset 'tiyn'", "did you mean 'tiny'")


# 13
def test_detector_folder_without_weights(tmp_path, small_dataset):
    folder = tmp_path / "gdino"
    shutil.copytree(
        Path(__import__("os").environ["SAM3D_CACHE"]) / "models/grounding-dino-tiny-random", folder
    )
    (folder / "model.safetensors").unlink()
    out = tmp_path / "store"
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--detector", str(folder)
    )
    failed(code, output, out, str(folder), "model.safetensors")
    assert not (out / "manifest.json").exists()


# 14
def test_teacher_path_that_is_no_teacher(tmp_path, small_dataset):
    (tmp_path / "teacher").mkdir()
    out = tmp_path / "store"
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--teacher", str(tmp_path / "teacher")
    )
    failed(code, output, out, str(tmp_path / "teacher"), "not a teacher folder")


# 15
def test_default_preset_needs_a_teacher(tmp_path, small_dataset):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out))
    failed(code, output, out, "--teacher", "sam3d teacher convert")


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory) -> Path:
    from fixtures.bags import write_ros1_bag
    from sam3d.demo.sample import make_episode

    bag = tmp_path_factory.mktemp("bag") / "run.bag"
    write_ros1_bag(
        bag,
        [make_episode(seed=0, n_frames=4, cameras={"observation.images.front": (32, 32)})],
        encodings={"observation.images.front": "rgb8"},
    )
    return bag


# 16
def test_bag_without_mapping(tmp_path, tiny_bag):
    out = tmp_path / "store"
    code, output = annotate(str(tiny_bag), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, str(tiny_bag), "--mapping", "sam3d ingest inspect")
    assert not out.exists()


# 17
def test_mapping_naming_a_missing_topic(tmp_path, tiny_bag):
    mapping = tmp_path / "m.toml"
    mapping.write_text(
        '[[cameras]]\ntopic = "/camera/nope/image_raw"\nkey = "observation.images.front"\n'
        '[state]\ntopic = "/joint_states"\n[action]\ntopic = "/action"\n'
        '[instruction]\ntopic = "/instruction"\n'
    )
    out = tmp_path / "store"
    code, output = annotate(str(tiny_bag), "--out", str(out), "--preset", "tiny", "--mapping", str(mapping))
    failed(code, output, out, "/camera/nope/image_raw")
    assert not (out / "dataset").exists()  # the conversion is atomic: nothing half-written


# 18
def test_corrupt_video_mid_run_names_file_episode_and_frame(tmp_path, small_dataset):
    ds = copy_dataset(small_dataset, tmp_path / "ds")
    video = next((ds / "videos").rglob("*.mp4"))
    data = bytearray(video.read_bytes())
    # Episodes share one file; garble its second half (episodes 1-2) and keep the container header.
    half = len(data) // 2
    data[half:] = bytes(len(data) - half)
    video.write_bytes(bytes(data))
    out = tmp_path / "store"
    code, output = annotate(str(ds), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, str(video), "episode 1", "observation.images.front")
    assert verify_code(out) == 3  # resumable: the episodes before the bad one are done
    assert "incomplete (resumable) (1/3 episodes)" in output  # verify ran at the end of the failed run


# 19
def test_nan_in_state_names_episode_and_frame(tmp_path, small_dataset):
    ds = copy_dataset(small_dataset, tmp_path / "ds")
    data = next((ds / "data").rglob("*.parquet"))
    t = pq.read_table(data)
    state = t.column("observation.state").to_pylist()
    ep = t.column("episode_index").to_pylist()
    row = next(i for i, e in enumerate(ep) if e == 1) + 3  # episode 1, frame 3
    state[row] = [float("nan")] * len(state[row])
    idx = t.schema.get_field_index("observation.state")
    t = t.set_column(idx, t.schema.field(idx), pa.array(state, type=t.schema.field(idx).type))
    pq.write_table(t, data)
    out = tmp_path / "store"
    code, output = annotate(str(ds), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, "episode 1", "NaN", "row 3")


# 20
def test_unknown_camera(tmp_path, small_dataset):
    out = tmp_path / "store"
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--camera", "observation.images.top"
    )
    failed(code, output, out, "observation.images.top", "observation.images.front")
    assert not out.exists()


# 21
@pytest.mark.parametrize(
    ("option", "value"), [("--tau", "1.5"), ("--redetect-every", "0"), ("--batch-size", "0")]
)
def test_out_of_range_option(tmp_path, small_dataset, option, value):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", option, value)
    failed(code, output, out, option, value)


# 22
def test_llm_backend_without_its_model(tmp_path, small_dataset):
    out = tmp_path / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny", "--llm", "openai")
    failed(code, output, out, "--llm openai", "--llm-model")


# 23
def test_instruction_the_rules_cannot_parse_names_the_episode(tmp_path, small_dataset):
    ds = copy_dataset(small_dataset, tmp_path / "ds")
    tasks = pq.read_table(ds / "meta/tasks.parquet").to_pandas()
    # Rename the task of episode 2 (index 2 of TASKS) into something with no object.
    tasks.index = [("please" if i == 2 else name) for i, name in enumerate(tasks.index)]
    tasks.to_parquet(ds / "meta/tasks.parquet")
    out = tmp_path / "store"
    code, output = annotate(str(ds), "--out", str(out), "--preset", "tiny")
    failed(code, output, out, "episode 2", "subtasks", "--instruction", "--task-map", expect_code=2)
    assert verify_code(out) == 3


# 24
def test_dry_run_unknown_gpu(tmp_path, small_dataset):
    out = tmp_path / "store"
    code, output = annotate(
        str(small_dataset), "--out", str(out), "--preset", "tiny", "--dry-run", "--gpu", "tpu"
    )
    failed(code, output, out, "--gpu 'tpu'", "h100")
    assert not out.exists()


# 25
def test_mapping_file_missing(tmp_path, tiny_bag):
    out = tmp_path / "store"
    code, output = annotate(
        str(tiny_bag), "--out", str(out), "--preset", "tiny", "--mapping", str(tmp_path / "none.toml")
    )
    failed(code, output, out, "none.toml", "no such file", "sam3d ingest inspect")
    assert not out.exists()


def test_the_docs_list_every_kind():
    page = (Path(__file__).resolve().parents[3] / "docs" / "annotate.md").read_text()
    section = page.split("## Bad input")[1].split("\n## ")[0]
    kinds = [line for line in section.splitlines() if line.startswith("| ") and line[2:4].strip().isdigit()]
    assert len(kinds) >= 15
    assert np.all(np.diff([int(k.split("|")[1]) for k in kinds]) == 1)
