"""Every cache folder of both stages lives under `sam3d.schemas.fileio.cache_root()`: one rule."""

from __future__ import annotations


def test_every_cache_folder_is_under_the_root(monkeypatch, tmp_path):
    """The tiny models, the LLM answer cache and the LIBERO config all live under `cache_root()`."""
    from sam3d.annotate.pipeline.config import default_models_dir
    from sam3d.annotate.subtasks.config import default_cache_dir
    from sam3d.train.eval.libero_setup import default_config_dir

    monkeypatch.delenv("SAM3D_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    root = tmp_path / "sam3d"
    assert default_models_dir() == root / "models"
    assert default_cache_dir() == root / "subtasks"
    assert default_config_dir() == root / "libero"
