"""sam3d-vla: SAM3D-guided object-centric representation alignment for the pi0 policy.

One import namespace over the repository's top-level folders (a setuptools package-dir mapping):

- `sam3d.annotate` (`annotate/`): stage one, raw episodes -> feature store;
- `sam3d.schemas` (`schemas/`): the store contract, the only thing the two stages share;
- `sam3d.train` (`train/`): stage two, the `pi0_align` policy trained on the store;
- `sam3d.cli` (`sam3d/cli.py`): the `sam3d` command's root; `sam3d.demo`: `make demo` and its sample.
"""

__version__ = "0.1.0"
