"""Which skyloc reads a map: its manifest's format version and settings, checked before anything else is read.

A map this skyloc cannot read as it was written (a newer format version, or a setting of its config that this
skyloc does not know) is one SkylocError naming the manifest, the skyloc that wrote it (the manifest's
`skyloc_version`) and what to do: upgrade, open it with that skyloc, or learn it again. Settings an earlier skyloc
had are `skyloc.config.RETIRED`; docs/map-format.md, "A map opened by another skyloc".
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from skyloc import __version__
from skyloc.config import unknown_keys
from skyloc.errors import SkylocError


def check_readable(path: Path, data: dict[str, Any], reads: tuple[int, ...]) -> None:
    """SkylocError unless this skyloc reads the map as it was written: a format version it reads, and no setting
    in its config that it does not know (which it would otherwise refuse later, or misread). The message says which
    skyloc wrote the map (the manifest's `skyloc_version`; maps from before it say none) and what to do."""
    version, writer = data.get("version"), data.get("skyloc_version")
    written = f"skyloc {writer}" if isinstance(writer, str) else "a skyloc that recorded no version"
    if type(version) is int and version > max(reads):
        raise SkylocError(f"{path}: this map was written by {written} in map format {version}; this skyloc "
                          f"({__version__}) reads map formats up to {max(reads)}: upgrade skyloc to open it")
    if version not in reads or type(version) is not int:
        raise SkylocError(f"{path}: map format version {version!r} is not supported (this skyloc reads "
                          f"{', '.join(map(str, reads))})")
    unknown = unknown_keys(data.get("config"))
    if unknown:
        mine, theirs = _release(__version__), _release(writer)
        if mine and theirs > mine:
            todo = f"upgrade skyloc to {writer} or later to open it"
        elif theirs and theirs < mine:
            todo = f"open it with skyloc {writer}, or learn it again with this one"
        else:
            todo = "open it with the skyloc that wrote it, or learn it again with this one"
        raise SkylocError(f"{path}: this map was written by {written} (map format {version}) with settings this "
                          f"skyloc ({__version__}) does not know: {', '.join(unknown)}; {todo}")


def _release(version: Any) -> tuple[int, ...]:
    """A version's release numbers ("0.2.1" → (0, 2, 1)); () where there is none to compare."""
    parts = re.match(r"\d+(\.\d+)*", version) if isinstance(version, str) else None
    return tuple(int(p) for p in parts.group().split(".")) if parts else ()
