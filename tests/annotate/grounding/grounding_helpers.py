"""Helpers shared by the grounding tests (imported by name: this folder is on sys.path under pytest)."""

from __future__ import annotations

import numpy as np


def subtasks_for(episode_index: int, length: int, spans, targets, instruction: str = "test"):
    """`EpisodeSubtasks` over inclusive `spans` with the given target phrases."""
    from sam3d.schemas.records import EpisodeSubtasks, Subtask

    return EpisodeSubtasks(
        episode_index=episode_index,
        instruction=instruction,
        length=length,
        backend="rules",
        assignment="gripper_events",
        subtasks=[
            Subtask(text=f"pick up the {t}", target=t, start_frame=s, end_frame=e)
            for (s, e), t in zip(spans, targets, strict=True)
        ],
    )


def assert_valid_rows(result, episode, grid=None):
    """Every (frame, camera) has one result, in frame-then-camera order, each a well-formed store row:
    a mask (decodable RLE of the frame's size, token mask from it) or an explicit no-target record."""
    import pyarrow as pa

    from sam3d.schemas import codec
    from sam3d.schemas.manifest import StudentGrid
    from sam3d.schemas.records import FRAME_ROWS_SCHEMA, FrameRow

    grid = grid or StudentGrid()
    cams = list(episode.cameras)
    n = episode.subtasks.length
    assert len(result.results) == n * len(cams)
    rows = []
    for i, r in enumerate(result.results):
        frame, cam = divmod(i, len(cams))
        assert (r.frame_index, r.camera) == (frame, cams[cam])
        assert r.index == episode.index_start + frame
        assert r.subtask_index == episode.subtasks.subtask_of_frame(frame)
        h, w = np.asarray(episode.frames[r.camera][frame : frame + 1]).shape[1:3]
        assert (r.mask_height, r.mask_width) == (h, w)
        row = r.to_row()
        bits = codec.bitmap_unpack(row["token_mask"], grid.tokens_per_camera)
        if r.has_target:
            assert r.source in ("detection", "track") and r.reason is None
            mask = codec.rle_decode(row["mask_rle"], (h, w))
            assert mask.any() and r.box is not None and 0.0 <= r.score <= 1.0
            x0, y0, x1, y1 = r.box
            assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
        else:
            assert r.source == "none" and r.reason in ("not_detected", "lost", "bad_seed")
            assert row["mask_rle"] == [] and row["box"] is None and row["score"] is None
            assert not bits.any()
        count = int(bits.sum())
        FrameRow(**row, token_offset=0, token_count=count)  # validates the contract's constraints
        rows.append(dict(row, token_offset=0, token_count=count))
    table = pa.Table.from_pylist(rows, schema=FRAME_ROWS_SCHEMA)
    assert table.num_rows == len(rows)
    return table
