"""Digests that tie alignment constants to the geometry they belong to, and input files to a run.

``geometry_digest(geo)``: "sha256:" + the SHA-256 of a canonical text of what
the meaning of a set of constants depends on: every module's id, nominal
position (rounded to 1e-9 mm) and rotation (rounded to 1e-12), and the
alignables (name, modules, frame). Resolutions, material, bounds, the field,
the free dofs and the geometry's name do not enter: constants stay valid when
they change. The same geometry written as YAML or JSON, with ``rotation`` or
``orientation``, gives the same digest.
"""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from .errors import InputError

__all__ = ["geometry_digest", "geometry_ref", "file_digest"]


def _nums(values, digits: int) -> list:
    """Each value rounded (Python's correctly rounded `round`) to `digits` decimals, as repr."""
    return [repr(round(v, digits) + 0.0) for v in values]  # + 0.0: -0.0 -> 0.0


def geometry_digest(geometry) -> str:
    """'sha256:<64 hex>' of the nominal geometry (modules and alignables; see the module doc)."""
    mods = sorted(geometry.modules, key=lambda m: int(m.id))
    # every module's numbers in one array each (one conversion, not one per module)
    pos = _nums(np.array([np.asarray(m.position, dtype=np.float64).ravel() for m in mods]).ravel().tolist(), 9)
    rot = _nums(np.array([np.asarray(m.rotation, dtype=np.float64).ravel() for m in mods]).ravel().tolist(), 12)
    npos, nrot = (len(pos) // len(mods), len(rot) // len(mods)) if mods else (0, 0)
    rows = [[int(m.id), pos[k * npos:(k + 1) * npos], rot[k * nrot:(k + 1) * nrot]] for k, m in enumerate(mods)]
    als = [[a.name, sorted(int(i) for i in a.modules), a.frame] for a in geometry.alignables]
    text = json.dumps({"modules": rows, "alignables": als}, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def geometry_ref(geometry) -> dict:
    """{name, digest}: the ``geometry`` key of a constants file."""
    return {"name": str(geometry.name), "digest": geometry_digest(geometry)}


def file_digest(path) -> str:
    """'sha256:<64 hex>' of a file's bytes."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read file: {e.strerror or e}") from None
    return "sha256:" + h.hexdigest()


def input_record(path, role: str) -> dict:
    """Provenance of one input file: role, absolute path, size, digest."""
    p = os.path.abspath(os.fspath(path))
    return {"role": role, "path": p, "bytes": os.path.getsize(p) if os.path.exists(p) else None,
            "digest": file_digest(p)}
