"""One import namespace: only `sam3d` is installed, over the repository's top-level folders."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"annotate": "sam3d.annotate", "train": "sam3d.train", "schemas": "sam3d.schemas", "sam3d": "sam3d"}


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_every_package_folder_is_in_pyproject():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = set()
    for folder, name in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            on_disk.add(".".join([name, *rel.parts]))
    assert set(tool["packages"]) == on_disk
    assert tool["package-dir"] == {name: folder for folder, name in FOLDERS.items()}


@pytest.mark.parametrize("old", ["train", "schemas", "annotate", "sam3d_cli"])
def test_old_top_level_names_are_not_installed(tmp_path, old):
    res = _run(f"import {old}", tmp_path)
    assert res.returncode != 0 and "ModuleNotFoundError" in res.stderr, res.stderr


def test_the_namespace_imports_from_anywhere(tmp_path):
    res = _run(
        "import sam3d.train, sam3d.annotate, sam3d.schemas, sam3d.cli; print(sam3d.annotate.__file__)",
        tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()) == ROOT / "annotate" / "__init__.py"


def test_lerobot_discovers_the_policy_plugin_by_its_package_path(tmp_path):
    """What `lerobot-train --policy.discover_packages_path=sam3d.train.policy --policy.type=pi0_align` does
    before it parses the policy options."""
    res = _run(
        "from lerobot.configs.parser import load_plugin\n"
        "from lerobot.configs.policies import PreTrainedConfig\n"
        "load_plugin('sam3d.train.policy')\n"
        "print(PreTrainedConfig.get_choice_class('pi0_align').__module__)",
        tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "sam3d.train.policy.configuration_pi0_align"


def test_the_console_script_points_at_the_cli_root():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts == {"sam3d": "sam3d.cli:main"}
    res = subprocess.run([sys.executable, "-m", "sam3d.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "annotate" in res.stdout and "train" in res.stdout
