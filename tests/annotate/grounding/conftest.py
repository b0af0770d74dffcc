"""Fixtures of the grounding tests: the `tiny` preset (real Grounding DINO and SAM2.1 classes, tiny configs,
random weights) written to disk once and loaded back through `load_detector` / `load_segmenter`."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # The tiny models are small enough that torch's intra-op threads only fight the other test
    # processes on this 2-core machine (measured: 40 SAM2 video steps 0.6 s on 1 thread, several s on 2
    # under load). Restored after each module so other areas keep their setting.
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory):
    from sam3d.annotate.grounding.tiny import build_tiny

    return build_tiny(tmp_path_factory.mktemp("grounding") / "tiny")


@pytest.fixture(scope="session")
def detector(tiny_models):
    from sam3d.annotate.grounding.detect import load_detector

    return load_detector(tiny_models.detector, device="cpu")


@pytest.fixture(scope="session")
def segmenter(tiny_models):
    from sam3d.annotate.grounding.segment import load_segmenter

    return load_segmenter(tiny_models.segmenter, device="cpu")
