"""The distributed path, run locally: Ray Data with `ray.init(num_cpus=2)` and one actor of one CPU (an
actor pool holding every CPU deadlocks Ray Data's read tasks, ray#44687). The actor loads the models once
and annotates every episode; the driver alone writes the store."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest
from pipeline_helpers import verify_code


@pytest.fixture(scope="module")
def local_ray():
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_actor_pool_matches_the_local_run(tmp_path, small_dataset, reference_store, local_ray):
    from safetensors.numpy import load_file

    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    out = tmp_path / "store"
    cfg = AnnotateConfig(
        dataset=str(small_dataset), out=out, preset="tiny", executor="ray", workers=1, progress=False
    )
    summary = run(cfg, echo=lambda *a: None)
    assert summary["verify"] == 0 and verify_code(out) == 0
    ref = json.loads((reference_store / "annotate_summary.json").read_text())
    assert summary["calls"] == ref["calls"]
    # The episodes went through the actor pool, results back to the driver in episode order.
    journal = [json.loads(line) for line in (out / "journal.jsonl").open()]
    assert [(e["event"], e["episode_index"]) for e in journal] == [
        (ev, i) for i in range(3) for ev in ("started", "done")
    ]
    for e in range(3):
        for kind in ("subtasks/chunk-000/episode_{:06d}.json", "frames/chunk-000/episode_{:06d}.parquet"):
            rel = kind.format(e)
            if rel.endswith(".parquet"):
                assert pq.read_table(out / rel).equals(pq.read_table(reference_store / rel))
            else:
                assert (out / rel).read_bytes() == (reference_store / rel).read_bytes()
        # Ray gives an actor of one CPU one torch thread; the reductions then round differently in the
        # last bit of some fp16 values (the same executor and thread count reproduce bytes exactly).
        rel = f"tokens/chunk-000/episode_{e:06d}.safetensors"
        a, b = load_file(out / rel)["tokens"], load_file(reference_store / rel)["tokens"]
        assert a.shape == b.shape
        np.testing.assert_allclose(a.astype(np.float32), b.astype(np.float32), atol=2e-3)


def test_an_actors_error_reaches_the_cli_as_itself(tmp_path, small_dataset, local_ray):
    import shutil

    from sam3d.annotate.ingest.base import IngestError
    from sam3d.annotate.pipeline.config import AnnotateConfig
    from sam3d.annotate.pipeline.run import run

    ds = tmp_path / "ds"
    shutil.copytree(small_dataset, ds)
    video = next((ds / "videos").rglob("*.mp4"))
    data = bytearray(video.read_bytes())
    data[len(data) // 2 :] = bytes(len(data) - len(data) // 2)
    video.write_bytes(bytes(data))
    out = tmp_path / "store"
    cfg = AnnotateConfig(dataset=str(ds), out=out, preset="tiny", executor="ray", progress=False)
    with pytest.raises(IngestError, match="episode 1"):
        run(cfg, echo=lambda *a: None)
    assert verify_code(out) == 3  # episode 0 done, resumable
