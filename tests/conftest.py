"""The test tiers, an offline environment, and the fixture factories (`tests/fixtures/factories.py`)."""

from __future__ import annotations

import os

# Nothing may reach a model or dataset hub from the tests (set before lerobot/transformers import).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("USE_HUB_KERNELS", "0")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

# Datasets, bags and stores written by the real libraries, for every test (lerobot's dataset_factories style).
pytest_plugins = ["fixtures.factories"]

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_SAMPLES = PROJECT_ROOT.parent / "shared" / "samples"


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", help="run tests marked slow (long CPU runs)")


# Modules that hold the default tier's longest tests (a minute or more on 2 cores). They run first, so that
# under `pytest -n 2` (make test) no worker is left with one long test at the end while the other idles.
LONG_MODULES = (
    "tests/train/test_probe.py",
    "tests/test_samples_so101.py",
    "tests/train/test_train_export.py",
    "tests/train/eval/test_libero.py",
    "tests/train/eval/test_libero_env.py",
    "tests/train/eval/test_calvin.py",
    "tests/train/eval/test_calvin_oracle.py",
    "tests/train/eval/test_libero_expert.py",
    "tests/annotate/pipeline/test_kill_resume.py",
    "tests/test_store_compat.py",
    "tests/annotate/pipeline/test_demo.py",
)


def pytest_collection_modifyitems(config, items):
    import torch

    rank = {m: i for i, m in enumerate(LONG_MODULES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::")[0], len(LONG_MODULES)))  # stable

    skip_slow = pytest.mark.skip(reason="slow tier: long CPU run; use --run-slow (make test-all)")
    skip_gpu = pytest.mark.skip(reason="gpu tier: needs a CUDA GPU, none present")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--run-slow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and not torch.cuda.is_available():
            item.add_marker(skip_gpu)


@pytest.fixture(scope="session")
def shared_samples() -> Path:
    """`../shared/samples/` beside the project (real files from other projects). A user's clone has none."""
    if not SHARED_SAMPLES.is_dir():
        pytest.skip(f"real sample files not present at {SHARED_SAMPLES} (only in the development checkout)")
    return SHARED_SAMPLES
