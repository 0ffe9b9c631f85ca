"""Per-cell result cache: one small JSON file per (resolved configuration, seed, input, code) hash.

The key covers everything a cell's numbers depend on, so a cached entry is never stale:
- the fully resolved configuration (every key, defaults included) and the seed,
- the input's identity (a fingerprint of the data the cells share),
- the code's identity (a hash of the toolkit sources that compute results; the sweep's own
  orchestration and the CLI are excluded, so editing a report does not invalidate results).
Entries are written atomically (temporary file + rename), so an interrupted sweep leaves only
complete entries behind and resumes where it stopped.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from toolkit.io.atomic import write_text
from toolkit.sources import ROOT, source_hash

CACHE_FORMAT = 1
# Parts of the package that do not influence a cell's numbers.
_CODE_EXCLUDE = ("sweep", "cli")


def canonical_json(data: Any) -> str:
    """Deterministic JSON (sorted keys, inf/nan spelled out) for hashing."""
    return json.dumps(_jsonable(data), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    if isinstance(v, (str, int, bool)) or v is None:
        return v
    if hasattr(v, "item"):  # numpy scalar
        return _jsonable(v.item())
    return str(v)


@functools.cache
def code_identity() -> str:
    """A hash of the toolkit's result-computing sources (every .py outside sweep/ and cli/)."""
    files = [p for p in sorted(ROOT.rglob("*.py")) if p.relative_to(ROOT).parts[0] not in _CODE_EXCLUDE]
    return source_hash(files)


def cell_key(config_dict: Mapping[str, Any], seed: int, input_id: str, code_id: str | None = None) -> str:
    """The cache key of one (cell, seed) task."""
    payload = {
        "format": CACHE_FORMAT,
        "config": config_dict,
        "seed": int(seed),
        "input": input_id,
        "code": code_identity() if code_id is None else code_id,
    }
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:32]


class CellCache:
    """Cached outcomes under `root/<key[:2]>/<key>.json`; only successful cells are stored."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict[str, Any] | None:
        path = self.path(key)
        try:
            data = json.loads(path.read_text(encoding="utf-8"), parse_constant=_parse_constant)
        except (OSError, ValueError):
            return None  # missing or unreadable: recompute (an unreadable entry is overwritten)
        if not isinstance(data, dict) or data.get("key") != key or data.get("format") != CACHE_FORMAT:
            return None
        return data

    def put(self, key: str, record: Mapping[str, Any]) -> Path:
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {"format": CACHE_FORMAT, "key": key, **record}
        return write_text(path, json.dumps(data, sort_keys=True, indent=1, allow_nan=True))


def _parse_constant(name: str) -> float:
    return {"Infinity": math.inf, "-Infinity": -math.inf, "NaN": math.nan}[name]
