"""The store's format version and its compatibility rule.

`MAJOR.MINOR`. A reader of version `R` opens a store of version `S` when `S.major == R.major` and
`S.minor <= R.minor`: minor versions only add optional fields, major versions change the layout or the
meaning of a field. Anything else is refused with both versions in the message.
"""

from __future__ import annotations

from sam3d.errors import UserError

FORMAT_VERSION = "1.0"


class IncompatibleStoreError(UserError, ValueError):
    """The store was written under a format version this code cannot read."""


def parse_version(text: str) -> tuple[int, int]:
    try:
        major, minor = text.split(".")
        return int(major), int(minor)
    except ValueError as e:
        raise IncompatibleStoreError(f"format version {text!r} is not of the form MAJOR.MINOR") from e


def is_compatible(store_version: str, reader_version: str = FORMAT_VERSION) -> bool:
    s_major, s_minor = parse_version(store_version)
    r_major, r_minor = parse_version(reader_version)
    return s_major == r_major and s_minor <= r_minor


def check_compatible(store_version: str, reader_version: str = FORMAT_VERSION) -> None:
    if not is_compatible(store_version, reader_version):
        raise IncompatibleStoreError(
            f"store format version {store_version} cannot be read by this sam3d (reads {reader_version}: "
            f"same major version, minor <= {parse_version(reader_version)[1]}). "
            "Re-annotate the dataset, or install the sam3d version that wrote it."
        )
