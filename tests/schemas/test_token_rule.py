"""The token-mask rule's small-object fallback (`sam3d.schemas.grid`), its record in the manifest, and the
contract helpers `sam3d verify` and the annotate summary use."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest

from sam3d.schemas import codec
from sam3d.schemas.grid import (
    cell_coverage,
    empty_target_rows,
    is_small_object,
    small_object_count,
    token_cells,
    token_mask,
)
from sam3d.schemas.manifest import Manifest, StudentGrid, TokenMaskRule

GRID = StudentGrid()


def _mask(shape, rect):
    m = np.zeros(shape, bool)
    m[rect[0] : rect[2], rect[1] : rect[3]] = True
    return m


@pytest.mark.parametrize(
    "shape,rect",
    [((256, 256), (100, 100, 104, 103)), ((256, 256), (10, 10, 18, 30)), ((480, 640), (200, 300, 206, 340))],
)
def test_a_small_object_gets_its_best_covered_cells(shape, rect):
    mask = _mask(shape, rect)
    cov = cell_coverage(mask, GRID)
    assert 0 < cov.max() < 0.5  # no cell reaches tau
    none = token_cells(mask, GRID, TokenMaskRule(fallback="none"))
    assert not none.any() and is_small_object(mask, GRID, TokenMaskRule())
    cells = token_cells(mask, GRID, TokenMaskRule())
    assert cells.sum() >= 1 and cells[np.unravel_index(cov.argmax(), cov.shape)]
    # Exactly the best cell(s) and every cell at or above the floor, nothing that the mask misses.
    expect = (cov >= cov.max() - 1e-9) | (cov >= 0.25 - 1e-9)
    np.testing.assert_array_equal(cells, expect & (cov > 0))
    low = token_cells(mask, GRID, TokenMaskRule(fallback_floor=0.0))
    np.testing.assert_array_equal(low, cov > 1e-9)  # floor 0: every touched cell


def test_the_fallback_leaves_normal_objects_and_empty_masks_alone():
    big = _mask((256, 256), (40, 40, 120, 150))
    np.testing.assert_array_equal(
        token_mask(big, GRID, TokenMaskRule()), token_mask(big, GRID, TokenMaskRule(fallback="none"))
    )
    assert not is_small_object(big, GRID, TokenMaskRule())
    empty = np.zeros((256, 256), bool)
    assert not token_mask(empty, GRID, TokenMaskRule()).any() and not is_small_object(
        empty, GRID, TokenMaskRule()
    )
    # Dilation grows the fallback's cells like any others.
    tiny = _mask((256, 256), (100, 100, 103, 103))
    assert token_mask(tiny, GRID, TokenMaskRule(dilation=1)).sum() == 9


def test_the_rule_is_recorded_and_old_manifests_read_as_no_fallback():
    assert TokenMaskRule().model_dump() == {
        "tau": 0.5,
        "dilation": 0,
        "fallback": "best-covered",
        "fallback_floor": 0.25,
    }
    # fallback off dumps as the 1.0 rule (same bytes, same step config hash).
    assert TokenMaskRule(fallback="none").model_dump() == {"tau": 0.5, "dilation": 0}
    base = {
        "package_version": "0.1.0",
        "source": {"kind": "lerobot", "path": "x", "fingerprint": "0" * 64, "dataset_root": "x"},
        "fps": 10,
        "episodes": [0],
        "cameras": ["observation.images.a"],
        "teacher": {"name": "t", "weights_sha256": "0" * 64, "block": 2, "dim": 64},
    }
    old = Manifest.model_validate_json(json.dumps(base | {"token_mask": {"tau": 0.5, "dilation": 0}}))
    assert old.token_mask.fallback == "none" and old.teacher.inputs == "image"
    new = Manifest.model_validate_json(Manifest(**base, token_mask=TokenMaskRule()).to_json())
    assert new.token_mask == TokenMaskRule() and new.token_mask.fallback == "best-covered"


def test_contract_helpers_find_empty_target_rows_and_count_small_objects():
    tiny, big = _mask((64, 64), (10, 10, 12, 12)), _mask((64, 64), (0, 0, 40, 40))
    rows = []
    for has, m, tm in [
        (True, big, token_mask(big, GRID, TokenMaskRule())),
        (True, tiny, np.zeros(256, bool)),  # the 1.0 rule: a target without tokens
        (False, None, np.zeros(256, bool)),
        (True, tiny, token_mask(tiny, GRID, TokenMaskRule())),
    ]:
        rows.append(
            {
                "has_target": has,
                "mask_height": 64,
                "mask_width": 64,
                "mask_rle": codec.rle_encode(m) if m is not None else [],
                "token_mask": codec.bitmap_pack(tm),
            }
        )
    table = pa.Table.from_pylist(rows)
    assert empty_target_rows(table) == [1]
    assert empty_target_rows({k: [r[k] for r in rows] for k in rows[0]}) == [1]
    assert small_object_count(rows, GRID, TokenMaskRule()) == 2
