"""`sam3d inspect`: the drawings sit where the store says (checked against the fixture's ground-truth
masks), the report puts the worst episodes first, and the MP4s hold every frame."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from sam3d.schemas import codec


def _row(episode, cam: str, t: int, grid, with_tokens: bool = True) -> dict:
    from sam3d.schemas import grid as gridlib
    from sam3d.schemas.manifest import TokenMaskRule

    mask = episode.masks[cam][episode.target_of_frame(t)][t]
    tm = (
        gridlib.token_mask(mask, grid, TokenMaskRule())
        if with_tokens
        else np.zeros(grid.tokens_per_camera, bool)
    )
    return {
        "frame_index": t,
        "has_target": True,
        "mask_rle": codec.rle_encode(mask),
        "mask_height": mask.shape[0],
        "mask_width": mask.shape[1],
        "box": None,
        "score": None,
        "token_mask": codec.bitmap_pack(tm),
    }, mask


def test_mask_overlay_sits_on_the_ground_truth_object(two_camera_episodes):
    from sam3d.annotate.report.draw import draw_frame
    from sam3d.schemas.manifest import StudentGrid

    grid = StudentGrid()
    ep = two_camera_episodes[2]
    for cam in ep.frames:  # the letterboxed 96x128 front camera and the square wrist camera
        t = ep.subtask_spans[-1][0] + 2
        row, mask = _row(ep, cam, t, grid, with_tokens=False)
        rgb = ep.frames[cam][t]
        drawn = draw_frame(rgb, row, "label", (255, 0, 255), grid, min_size=384)
        s = int(np.ceil(384 / min(rgb.shape[:2])))
        body = drawn[34:].astype(int)  # below the label bar
        base = np.kron(rgb, np.ones((s, s, 1), rgb.dtype)).astype(int)
        tinted = np.abs(body - base).max(axis=2) > 45  # grid lines change a pixel by less than that
        expect = np.kron(mask, np.ones((s, s), bool))
        iou = (tinted & expect).sum() / (tinted | expect).sum()
        assert iou > 0.97, (cam, iou)


def test_token_cells_drawn_over_the_masked_cells(two_camera_episodes):
    from sam3d.annotate.report.draw import grid_rects
    from sam3d.schemas import grid as gridlib
    from sam3d.schemas.manifest import StudentGrid

    grid = StudentGrid()
    ep = two_camera_episodes[0]
    for cam, vid in ep.frames.items():
        h, w = vid.shape[1:3]
        rects = grid_rects(h, w, grid)
        valid = gridlib.valid_cells((h, w), grid).ravel()
        # Cells over the letterbox padding have no image under them: empty rectangles; the others tile
        # the frame exactly.
        areas = np.array([max(0, x1 - x0) * max(0, y1 - y0) for x0, y0, x1, y1 in rects])
        assert np.all(areas[~valid] == 0) and np.all(areas[valid] > 0)
        assert abs(areas.sum() - h * w) < 1e-6
        t = 5
        row, mask = _row(ep, cam, t, grid)
        cells = codec.bitmap_unpack(row["token_mask"], grid.tokens_per_camera)
        # Each object cell's rectangle is covered >= tau by the mask (the token rule, seen in pixels).
        for on, (x0, y0, x1, y1) in zip(cells, rects, strict=True):
            if on:
                ys, xs = np.mgrid[0:h, 0:w]
                inside = (xs + 0.5 >= x0) & (xs + 0.5 < x1) & (ys + 0.5 >= y0) & (ys + 0.5 < y1)
                assert mask[inside].mean() >= 0.4


def test_report_worst_first_pngs_and_videos(tmp_path, gt_store, two_camera_episodes):
    import av

    from sam3d.cli import app

    out = tmp_path / "inspect"
    res = CliRunner().invoke(
        app, ["inspect", str(gt_store), "--out", str(out), "--worst", "1", "--frames", "3"]
    )
    assert res.exit_code == 0, res.output
    stats = json.loads((out / "stats.json").read_text())
    keys = [(-s["without_target"] / s["camera_frames"], s["mean_mask_area"]) for s in stats]
    assert keys == sorted(keys)  # worst first: most camera-frames without target, then smallest masks
    worst = stats[0]["episode_index"]
    ep_dir = out / f"episode_{worst:06d}"
    pngs = sorted(ep_dir.glob("frame_*.png"))
    assert len(pngs) >= 3
    for cam in two_camera_episodes[worst].frames:
        with av.open(str(ep_dir / f"{cam}.mp4")) as c:
            assert sum(1 for _ in c.decode(video=0)) == two_camera_episodes[worst].length
    html = (out / "report.html").read_text()
    order = [html.index(f"<tr id='row{s['episode_index']}'>") for s in stats]
    assert order == sorted(order)
    assert html.count("<svg") == len(stats)  # one subtask timeline per episode
    assert f"<a href='#ep{worst}'>" in html  # the rendered episode links to its frames and videos
    assert "no target" in html and stats[0]["without_target"] > 0


def test_inspect_bad_input(tmp_path, gt_store):
    from sam3d.cli import app

    res = CliRunner().invoke(app, ["inspect", str(gt_store), "--episode", "99", "--out", str(tmp_path / "i")])
    assert res.exit_code == 2 and "episode 99 is not in the store" in res.output
    res = CliRunner().invoke(app, ["inspect", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "no manifest" in res.output
