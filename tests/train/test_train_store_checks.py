"""`sam3d train` trains only on a store that verifies: a corrupt one (a flipped byte, a cut pack) or an
incomplete one (episodes not annotated) exits 2 before anything is written; `--allow-incomplete` trains on
the finished episodes only; a pack changed mid-run stops the run naming it, the last checkpoint intact."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sam3d.schemas import layout

PACK = layout.episode_path("tokens", 1)


def _copy(sample_store: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(sample_store, tmp_path / "store"))


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-5] ^= 0xFF  # inside the token data, past the safetensors header
    path.write_bytes(bytes(data))


def _unfinish(store: Path, episodes: set[int]) -> None:
    """The journal of an annotation stopped before `episodes` were done (their `started` lines kept)."""
    journal = store / layout.JOURNAL
    lines = [x for x in journal.read_text().splitlines() if x]
    kept = [
        x
        for x in lines
        if not (json.loads(x)["event"] == "done" and json.loads(x)["episode_index"] in episodes)
    ]
    journal.write_text("".join(x + "\n" for x in kept))


@pytest.mark.parametrize(
    "case, verify, expect",
    [
        ("flipped", "full", [PACK, "sha256 differs", "sam3d verify"]),
        ("cut", "full", [PACK, "sam3d verify"]),
        ("cut", "quick", [PACK, "unreadable token pack", "sam3d verify"]),
        (
            "missing",
            "full",
            ["incomplete", "2 of the dataset's 4 episodes", "episodes 2, 3", "--allow-incomplete"],
        ),
    ],
)
def test_a_store_that_does_not_verify_exits_2_before_writing_out(
    case, verify, expect, sample_store, tmp_path
):
    from sam3d.cli import app

    store = _copy(sample_store, tmp_path)
    pack = store / PACK
    if case == "flipped":
        _flip_byte(pack)
    elif case == "cut":
        pack.write_bytes(pack.read_bytes()[: pack.stat().st_size // 2])
    else:
        _unfinish(store, {2, 3})
    out = tmp_path / "run"
    res = CliRunner().invoke(
        app, ["train", "--cache", str(store), "--out", str(out), "--steps", "1", "--verify", verify]
    )
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())  # the error line, unwrapped
    for part in expect:
        assert part in text, text
    assert "Traceback" not in res.output
    assert not out.exists()


def test_allow_incomplete_trains_on_the_finished_episodes_only(sample_store, tmp_path, tiny_cfg):
    from sam3d.train.loop import run

    store = _copy(sample_store, tmp_path)
    _unfinish(store, {1, 3})
    out = run(tiny_cfg(store, tmp_path / "run", steps=1, allow_incomplete=True))
    resolved = json.loads((out / "train_config.json").read_text())["store"]
    assert resolved["episodes"] == [0, 2] and resolved["episodes_left_out"] == [1, 3]
    assert resolved["frames_sampled"] == 60  # 2 episodes x 30 frames, out of the dataset's 120
    assert resolved["verify"]["mode"] == "full" and resolved["verify"]["bytes_hashed"] > 0


def test_checked_reader_reads_what_the_store_reader_reads_and_refuses_a_changed_pack(sample_store, tmp_path):
    from sam3d.schemas.store import StoreReader
    from sam3d.train.join import PackReadError
    from sam3d.train.store_checks import open_checked_store

    store = _copy(sample_store, tmp_path)
    checked, plain = open_checked_store(store), StoreReader(store)
    picks = [0, 3, 31, 40, 95, 119]
    for a, b in zip(checked.lookup(picks), plain.lookup(picks), strict=True):
        np.testing.assert_array_equal(a, b)
    (store / PACK).write_bytes((store / PACK).read_bytes()[:100])  # cut under the open reader
    with pytest.raises(PackReadError, match="episode 1 cannot be read.*changed on disk") as err:
        checked.lookup([31])
    assert str(store / PACK) in str(err.value) and "last checkpoint is intact" in str(err.value)
    checked.lookup([0])  # the other packs still read


def test_a_pack_changed_mid_run_stops_it_naming_the_pack_and_the_last_checkpoint_stays(
    sample_store, tmp_path, tiny_cfg
):
    from sam3d.train.join import PackReadError
    from sam3d.train.loop import run
    from sam3d.train.policy.modeling_pi0_align import PI0AlignPolicy

    store = _copy(sample_store, tmp_path)
    out = tmp_path / "run"
    last = out / "checkpoints" / "last"
    done = threading.Event()

    def change_packs_after_the_first_checkpoint():
        while not last.exists() and not done.wait(0.005):
            pass
        for e in range(4):  # every pack, so the next batch reads a changed one whatever it holds
            _flip_byte(store / layout.episode_path("tokens", e))

    watcher = threading.Thread(target=change_packs_after_the_first_checkpoint)
    watcher.start()
    try:
        with pytest.raises(PackReadError, match="changed on disk") as err:
            run(tiny_cfg(store, out, steps=8, save_every=1))
    finally:
        done.set()
        watcher.join()
    assert "/tokens/chunk-000/episode_00000" in str(err.value)
    ckpt = last.resolve()
    assert ckpt.name < "000008" and not list((out / "checkpoints").glob("*.tmp"))
    PI0AlignPolicy.from_pretrained(ckpt / "pretrained_model")  # complete and loadable
