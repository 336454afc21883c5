"""The one AOV grammar: what ``iso_aov``'s ``aovs`` parameter and ``--aovs`` accept.

Holds no Mitsuba classes (so it is never re-imported for a new variant), which lets
the scene loader and the command line check an AOV list before any scene loads.
"""

from __future__ import annotations

import re

#: AOV type -> channel suffixes, in output order.
AOV_TYPES: dict[str, tuple[str, ...]] = {
    "albedo": ("R", "G", "B"),
    "depth": ("T",),
    "position": ("X", "Y", "Z"),
    "uv": ("U", "V"),
    "geo_normal": ("X", "Y", "Z"),
    "sh_normal": ("X", "Y", "Z"),
    "dp_du": ("X", "Y", "Z"),
    "dp_dv": ("X", "Y", "Z"),
    "duv_dx": ("U", "V"),
    "duv_dy": ("U", "V"),
    "prim_index": ("I",),
    "shape_index": ("I",),
    "cell": ("I",),
}

#: Other names of AOV types: ``normal`` is the shading normal.
AOV_ALIASES = {"normal": "sh_normal"}

# EXR channel names are "<name>.<suffix>": a dot or a colon in the name would split them
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def parse_aovs(spec: str, name: str = "aovs", required: bool = False) -> list[tuple[str, str]]:
    """Parse ``"TYPE"`` / ``"NAME:TYPE"`` entries into ``[(name, type), ...]``.

    Entries are separated by commas and/or whitespace. A bare ``TYPE`` names
    its channels after itself (``depth`` gives ``depth.T``); a type may be
    an alias (``normal`` for ``sh_normal``), which comes back resolved.
    Names are letters, digits and ``_``, each used once. An empty ``spec``
    gives ``[]``, or, if ``required``, an error. Raises ``ValueError``
    starting with ``name`` (the parameter) and naming the offending entry.
    """
    if not isinstance(spec, str):
        raise ValueError(f"{name}: expected a string of AOV entries such as 'dd:depth,normal', got {spec!r}")
    entries = []
    seen: set[str] = set()
    known = ", ".join([*AOV_TYPES, *AOV_ALIASES])
    for token in (t for t in re.split(r"[,\s]+", spec) if t):
        parts = token.split(":")
        if len(parts) > 2 or not all(parts):
            raise ValueError(f"{name}: invalid AOV entry {token!r}: expected TYPE or NAME:TYPE such as 'depth' or 'dd:depth'")
        channel, kind = parts if len(parts) == 2 else (parts[0], parts[0])
        kind = AOV_ALIASES.get(kind, kind)
        if kind not in AOV_TYPES:
            raise ValueError(f"{name}: unknown AOV type {parts[-1]!r} in entry {token!r}; known types: {known}")
        if not _NAME.fullmatch(channel):
            raise ValueError(f"{name}: AOV entry {token!r}: the name must be letters, digits and '_'")
        if channel in seen:
            raise ValueError(f"{name}: AOV name {channel!r} is used twice in {spec!r}")
        seen.add(channel)
        entries.append((channel, kind))
    if required and not entries:
        raise ValueError(f"{name}: expected AOV entries such as 'depth,normal,cell', got {spec!r}")
    return entries


def format_aovs(entries: list[tuple[str, str]]) -> str:
    """``[(name, type), ...]`` as the ``aovs`` string that :func:`parse_aovs` reads back."""
    return ",".join(f"{channel}:{kind}" for channel, kind in entries)
