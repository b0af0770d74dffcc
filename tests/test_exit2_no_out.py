"""Every command that takes `--out` and exits 2 on bad input leaves no `--out` folder behind, or the folder it
found exactly as it found it (issue 15, papercuts)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from typer.testing import CliRunner

from sam3d.cli import app


def snapshot(path: Path) -> dict[str, bytes] | None:
    """Every file under `path` with its bytes (None: no such path), names beside it included (a temporary
    sibling left by an atomic write counts as written)."""
    if not path.exists():
        siblings = sorted(p.name for p in path.parent.glob(f"*{path.name}*"))
        return None if not siblings else {"siblings": json.dumps(siblings).encode()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()} | {
        "siblings": json.dumps(sorted(p.name for p in path.parent.glob(f"*{path.name}*"))).encode()
    }


def existing_out(tmp_path: Path) -> Path:
    """An --out folder that is already there, holding someone's file."""
    out = tmp_path / "existing"
    out.mkdir()
    (out / "mine.txt").write_text("keep me\n")
    return out


def run_exit2(args: list[str], out: Path) -> str:
    before = snapshot(out)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, f"exit {r.exit_code}:\n{r.output}"
    assert "Traceback" not in r.output
    assert snapshot(out) == before, f"--out {out} changed:\n{r.output}"
    return r.output


# --- ingest convert ---------------------------------------------------------------------------------------


def test_ingest_convert_without_mapping(ros1_bag, tmp_path):
    out = tmp_path / "ds"
    args = ["ingest", "convert", str(ros1_bag.path), "--out"]
    assert "needs a mapping file" in run_exit2([*args, str(out)], out)
    out = existing_out(tmp_path)
    run_exit2([*args, str(out)], out)


def test_ingest_convert_mapping_names_a_missing_topic(ros2_mcap_bag, tmp_path):
    r = CliRunner().invoke(
        app, ["ingest", "inspect", str(ros2_mcap_bag.path), "--mapping-out", str(tmp_path / "m.toml")]
    )
    assert r.exit_code == 0, r.output
    m = tmp_path / "m.toml"
    m.write_text(m.read_text().replace('"/joint_states"', '"/no/such/topic"', 1))
    for out in (tmp_path / "ds", existing_out(tmp_path)):
        args = ["ingest", "convert", str(ros2_mcap_bag.path), "--mapping", str(m), "--out", str(out)]
        message = run_exit2(args, out)
        assert "/no/such/topic" in message or "exists" in message


def test_annotate_mapping_names_a_missing_topic(ros2_mcap_bag, tmp_path):
    """The issue's case: it used to exit 2 leaving an --out folder that held only `journal.lock`."""
    r = CliRunner().invoke(
        app, ["ingest", "inspect", str(ros2_mcap_bag.path), "--mapping-out", str(tmp_path / "m.toml")]
    )
    assert r.exit_code == 0, r.output
    m = tmp_path / "m.toml"
    m.write_text(m.read_text().replace('"/joint_states"', '"/no/such/topic"', 1))
    for out in (tmp_path / "store", existing_out(tmp_path)):
        args = [
            "annotate",
            str(ros2_mcap_bag.path),
            "--mapping",
            str(m),
            "--preset",
            "tiny",
            "--out",
            str(out),
        ]
        run_exit2(args, out)


# --- train, export, probe (train/) ------------------------------------------------------------------------


def test_train_missing_store(tmp_path):
    for out in (tmp_path / "run", existing_out(tmp_path)):
        run_exit2(["train", "--cache", str(tmp_path / "nostore"), "--out", str(out)], out)


def _cut_pack(store: Path, tmp_path: Path) -> Path:
    bad = tmp_path / "cut_store"
    shutil.copytree(store, bad)
    pack = next(p for p in sorted(bad.rglob("*.safetensors")) if "token" in str(p) or "target" in str(p))
    pack.write_bytes(pack.read_bytes()[: pack.stat().st_size // 2])
    return bad


def test_train_store_with_a_cut_pack(sample_store, tmp_path):
    bad = _cut_pack(sample_store, tmp_path)
    out = tmp_path / "run"
    out_text = run_exit2(
        ["train", "--cache", str(bad), "--out", str(out), "--steps", "1", "--batch-size", "2"], out
    )
    assert "sam3d verify" in out_text


def test_export_missing_checkpoint(tmp_path):
    for out in (tmp_path / "plain", existing_out(tmp_path)):
        run_exit2(["export", str(tmp_path / "nockpt"), "--out", str(out)], out)


def test_probe_missing_store_and_policy(tmp_path):
    for out in (tmp_path / "probe", existing_out(tmp_path)):
        args = ["probe", "--policy", str(tmp_path / "nopol"), "--cache", str(tmp_path / "nostore")]
        run_exit2([*args, "--out", str(out)], out)


# --- eval (train/eval/) -----------------------------------------------------------------------------------


def test_eval_libero_bad_tasks_and_missing_checkpoint(tmp_path):
    for out in (tmp_path / "eval", existing_out(tmp_path)):
        base = ["eval", "libero", "--suite", "goal", "--trials", "1", "--out", str(out)]
        assert "--tasks [99]" in run_exit2([*base, "--policy", str(tmp_path / "nope"), "--tasks", "99"], out)
        assert "no such checkpoint" in run_exit2([*base, "--policy", str(tmp_path / "nope")], out)


# --- teacher convert, subtasks --dataset ------------------------------------------------------------------


def test_teacher_convert_missing_checkpoint(tmp_path):
    for out in (tmp_path / "teacher", existing_out(tmp_path)):
        run_exit2(["teacher", "convert", str(tmp_path / "x.safetensors"), "--out", str(out)], out)


def test_subtasks_dataset_that_is_not_lerobot(tmp_path):
    (tmp_path / "notds").mkdir()
    for out in (tmp_path / "subtasks", existing_out(tmp_path)):
        run_exit2(["subtasks", "--dataset", str(tmp_path / "notds"), "--out", str(out)], out)
