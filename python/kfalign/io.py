"""Reading and writing the contract's files: geometry (YAML/JSON), hits (Parquet), constants (JSON).

The contract is ``spec/formats.md``. Readers accept exactly it (extra keys and
columns are ignored); every problem with user input is an :class:`InputError`
whose message starts with the file path and names the module, row, column or
alignable concerned, e.g.::

    geom.yaml: modules[3] (id 7): resolution must be > 0, got -0.01
    hits.parquet: row 17 (event 3, track 1, module 5): sigma_u must be > 0, got -0.002

Writers produce files that their reader reads back exactly (floats are written
with ``repr`` precision) and replace the target atomically.
"""
from __future__ import annotations

import contextlib
import functools
import gc
import json
import math
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import yaml
from pydantic import ValidationError

from . import _core
from . import schema_files as _schema
from .errors import InputError
from .geometry import (
    DOFS,
    MEAS_DIM,
    Alignable,
    Geometry,
    Module,
    Scatterer,
)

__all__ = [
    "Hits",
    "read_geometry",
    "write_geometry",
    "geometry_to_dict",
    "read_hits",
    "write_hits",
    "check_hits",
    "bad_hits_mask",
    "hit_problem",
    "hit_problems",
    "read_constants",
    "write_constants",
    "CONSTANTS_FORMAT",
]

CONSTANTS_FORMAT = _schema.CONSTANTS_FORMAT
FIELD_TYPES = _schema.FIELD_TYPES
FRAMES = _schema.FRAMES
ROTATION_TOL = 1e-6


@dataclass
class Hits:
    """The hits table as numpy columns (one entry per measurement row).

    Optional contract columns that are absent are filled: sigma_u, sigma_v, p
    with NaN (meaning: use the module resolution / the default momentum), q
    with 0, vertex with -1.
    """

    event: np.ndarray  # int64
    track: np.ndarray  # int64
    module: np.ndarray  # int32
    u: np.ndarray  # float64
    v: np.ndarray  # float64 (NaN for 1-D measurements)
    sigma_u: Optional[np.ndarray] = None
    sigma_v: Optional[np.ndarray] = None
    p: Optional[np.ndarray] = None
    q: Optional[np.ndarray] = None
    vertex: Optional[np.ndarray] = None
    source: Optional[str] = None

    def __post_init__(self):
        src = self.source or "hits"
        self.event = _api_column(src, "event", self.event, np.int64)
        n = len(self.event)
        self.track = _api_column(src, "track", self.track, np.int64, n)
        self.module = _api_column(src, "module", self.module, np.int32, n)
        self.u = _api_column(src, "u", self.u, np.float64, n)
        self.v = _api_column(src, "v", self.v, np.float64, n)
        nan = lambda: np.full(n, np.nan)
        self.sigma_u = nan() if self.sigma_u is None else _api_column(src, "sigma_u", self.sigma_u, np.float64, n)
        self.sigma_v = nan() if self.sigma_v is None else _api_column(src, "sigma_v", self.sigma_v, np.float64, n)
        self.p = nan() if self.p is None else _api_column(src, "p", self.p, np.float64, n)
        self.q = np.zeros(n, np.int8) if self.q is None else _api_column(src, "q", self.q, np.int8, n)
        self.vertex = (np.full(n, -1, np.int64) if self.vertex is None
                       else _api_column(src, "vertex", self.vertex, np.int64, n))

    def __len__(self) -> int:
        return len(self.event)

    COLUMNS = ("event", "track", "module", "u", "v", "sigma_u", "sigma_v", "p", "q", "vertex")

    def columns(self) -> dict:
        """The ten contract columns by name."""
        return {c: getattr(self, c) for c in self.COLUMNS}


def _api_column(src: str, name: str, x, dtype, n: Optional[int] = None) -> np.ndarray:
    """One column of a Hits table as the contract's dtype, never cast silently: InputError
    naming the column (and the first offending row) for a wrong shape or length, a
    non-numeric or complex value, a NaN or fractional value in an integer column, or a
    value outside the integer type's range."""
    target = np.dtype(dtype)
    if x is None:
        raise InputError(f"{src}: column '{name}' is required")
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as e:
        raise InputError(f"{src}: column '{name}': not an array of numbers ({e})") from None
    if a.ndim != 1:
        raise InputError(f"{src}: column '{name}' must be one-dimensional (one value per hit), got shape {a.shape}")
    if n is not None and len(a) != n:
        raise InputError(f"{src}: column '{name}' has length {len(a)}, expected {n} (that of 'event')")
    if a.dtype == object:
        try:
            a = a.astype(np.float64) if target.kind == "f" else np.array(a.tolist())
        except (ValueError, TypeError):
            raise InputError(f"{src}: column '{name}' must hold numbers, got {_short(list(x[:3]))}...") from None
        if a.dtype == object or a.ndim != 1:
            raise InputError(f"{src}: column '{name}' must hold numbers")
    kind = a.dtype.kind
    if kind == "c":
        raise InputError(f"{src}: column '{name}' must be real, got complex values (dtype {a.dtype})")
    if kind not in "biuf":
        raise InputError(f"{src}: column '{name}' must hold numbers, got dtype {a.dtype}")
    if kind == "b":
        raise InputError(f"{src}: column '{name}' must hold numbers, got booleans")
    if target.kind == "f":
        return np.asarray(a, dtype=np.float64)
    info = np.iinfo(target)
    if kind == "f":
        bad = ~np.isfinite(a) | (a != np.round(a))
        if bad.any():
            r = int(np.argmax(bad))
            raise InputError(f"{src}: column '{name}' must hold integers, row {r} is {_fmt(a[r])} "
                             f"({int(bad.sum())} such row(s))")
        out_of = (a < info.min) | (a > info.max)
    else:
        src_info = np.iinfo(a.dtype)
        out_of = np.zeros(len(a), bool)
        if src_info.min < info.min:
            out_of |= a < info.min
        if src_info.max > info.max:
            out_of |= a > info.max
    if out_of.any():
        r = int(np.argmax(out_of))
        raise InputError(f"{src}: column '{name}': value {int(a[r])} at row {r} does not fit {target.name} "
                         f"({int(out_of.sum())} such row(s))")
    return a.astype(target, copy=False)


# --------------------------------------------------------------------------
# small helpers


def _short(x, limit: int = 60) -> str:
    s = repr(x)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _typename(x) -> str:
    return {dict: "mapping", list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(x), type(x).__name__
    )


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _fmt(x) -> str:
    """A number as it appears in messages: full precision, ints without '.0'."""
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return repr(float(x))


def _list_names(names, limit: int = 12) -> str:
    names = list(names)
    s = ", ".join(str(n) for n in names[:limit])
    return s + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def _leaf_encoder():
    """JSON text of a scalar or of a container of scalars, NaN and infinities refused: the C
    encoder made once (json.dumps, and JSONEncoder.encode, build a new one per call: most
    of the time of writing the constants of 20 000 alignables), else the library's own."""
    make = getattr(json.encoder, "c_make_encoder", None)
    if make is None:
        return json.JSONEncoder(allow_nan=False).encode
    enc = make(None, json.JSONEncoder().default, json.encoder.encode_basestring_ascii, None, ": ", ", ",
               False, False, False)
    string = json.encoder.encode_basestring_ascii

    def leaf(x) -> str:
        return string(x) if isinstance(x, str) else "".join(enc(x, 0))
    return leaf


_JSON_LEAF = _leaf_encoder()
_NESTED = (dict, list, tuple)


def _json_pretty(x, indent: int = 0) -> str:
    """JSON with one entry per line, but lists of numbers and flat mappings inline (matrix: a row per line)."""
    out: list = []
    _json_pretty_into(x, indent, out.append)
    return "".join(out)


def _json_pretty_into(x, indent: int, put) -> None:
    if isinstance(x, dict):
        if not any(isinstance(v, _NESTED) for v in x.values()):
            put(_JSON_LEAF(x))
            return
        inner = "\n" + " " * (indent + 2)
        sep = "{" + inner
        for k, v in x.items():
            put(sep)
            sep = "," + inner
            put(_JSON_LEAF(str(k)))
            put(": ")
            _json_pretty_into(v, indent + 2, put)
        put("\n" + " " * indent + "}")
    elif isinstance(x, (list, tuple)):
        if not any(isinstance(v, _NESTED) for v in x):
            put(_JSON_LEAF(list(x) if isinstance(x, tuple) else x))
            return
        inner = "\n" + " " * (indent + 2)
        sep = "[" + inner
        for v in x:
            put(sep)
            sep = "," + inner
            _json_pretty_into(v, indent + 2, put)
        put("\n" + " " * indent + "]")
    else:
        put(_JSON_LEAF(x))


def _read_text(path) -> str:
    src = str(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(f"{src}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{src}: is a directory, not a file") from None
    except OSError as e:
        raise InputError(f"{src}: cannot read file: {e.strerror or e}") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise InputError(f"{src}: not UTF-8 text (bad byte at line {line})") from None


def _atomic_write(path, write: Callable) -> None:
    """Write via ``write(binary_file)`` to a temporary file next to ``path``, then os.replace it."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = os.path.join(directory, f".{base}.{secrets.token_hex(6)}.tmp")
        try:
            fd = os.open(tmp, flags, 0o666)  # the umask applies, as for an ordinary file
            break
        except FileExistsError:
            continue
        except OSError as e:
            raise InputError(f"{path}: cannot write: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise InputError(f"{path}: cannot write: {e.strerror or e}") from None
        raise


# --------------------------------------------------------------------------
# YAML / JSON parsing
#
# PyYAML implements YAML 1.1, where `4e-3` is a *string*, `010` is octal 8 and
# `yes`/`no`/`on`/`off` are booleans. The loader below uses the YAML 1.2 core
# schema rules for numbers and booleans instead (JSON compatible), and rejects
# duplicate mapping keys (which YAML forbids and PyYAML silently drops).

_FLOAT_RE = re.compile(
    r"""^(?:[-+]?[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
    |[-+]?\.[0-9][0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
_INT_RE = re.compile(r"^(?:[-+]?[0-9][0-9_]*|[-+]?0x[0-9a-fA-F_]+|[-+]?0o[0-7_]+)$")
_BOOL_RE = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_REPLACED = {"tag:yaml.org,2002:float", "tag:yaml.org,2002:int", "tag:yaml.org,2002:bool"}
_NEW_RESOLVERS = [
    ("tag:yaml.org,2002:bool", _BOOL_RE, list("tTfF")),
    ("tag:yaml.org,2002:int", _INT_RE, list("-+0123456789")),
    ("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789.")),
]


# libyaml's parser (yaml.CSafeLoader) where PyYAML has it: several times faster on large
# geometries; the resolvers and constructors below are the same Python ones either way.
_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _Loader(_BaseLoader):
    pass


_Loader.yaml_implicit_resolvers = {
    k: [r for r in v if r[0] not in _REPLACED] for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
for _tag, _re, _first in _NEW_RESOLVERS:
    _Loader.add_implicit_resolver(_tag, _re, _first)


def _construct_int(loader, node):
    s = loader.construct_scalar(node).replace("_", "")
    sign = -1 if s.startswith("-") else 1
    s = s.lstrip("+-")
    if s.startswith("0x"):
        return sign * int(s[2:], 16)
    if s.startswith("0o"):
        return sign * int(s[2:], 8)
    return sign * int(s, 10)


def _construct_map(loader, node):
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key = loader.construct_object(key_node, deep=True)
        try:
            dup = key in seen
        except TypeError:  # unhashable: construct_mapping reports it
            continue
        if dup:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping", node.start_mark, f"found duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=True)


_Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
_Loader.add_constructor("tag:yaml.org,2002:map", _construct_map)


class _Dumper(yaml.SafeDumper):
    """Quotes every string that either YAML 1.1 or our loader would read as something else."""


for _tag, _re, _first in _NEW_RESOLVERS:
    _Dumper.add_implicit_resolver(_tag, _re, _first)


class _DuplicateKey(ValueError):
    pass


def _json_pairs(pairs):
    out = dict(pairs)
    if len(out) != len(pairs):  # a key given twice: name the first one
        seen = set()
        for k, _ in pairs:
            if k in seen:
                raise _DuplicateKey(k)
            seen.add(k)
    return out


def _parse_json(src: str, text: str):
    try:
        return json.loads(text, object_pairs_hook=_json_pairs)
    except _DuplicateKey as e:
        raise InputError(f"{src}: malformed JSON: duplicate key {e.args[0]!r}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{src}: malformed JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
    except (ValueError, RecursionError) as e:  # an integer of more than 4300 digits, deep nesting
        raise InputError(f"{src}: unreadable JSON: {e}") from None


class _NotPlain(Exception):
    """The document needs the full loader (tags, anchors, merge keys, duplicate keys, ...)."""


_FLOAT_TAG, _INT_TAG, _BOOL_TAG, _NULL_TAG, _STR_TAG = (
    "tag:yaml.org,2002:float", "tag:yaml.org,2002:int", "tag:yaml.org,2002:bool", "tag:yaml.org,2002:null",
    "tag:yaml.org,2002:str")


def _plain_scalar(loader, value: str):
    tag = loader.resolve(yaml.ScalarNode, value, (True, False))
    if tag == _STR_TAG:
        return value
    if tag == _INT_TAG:
        s = value.replace("_", "")
        sign = -1 if s.startswith("-") else 1
        s = s.lstrip("+-")
        if s.startswith("0x"):
            return sign * int(s[2:], 16)
        if s.startswith("0o"):
            return sign * int(s[2:], 8)
        return sign * int(s, 10)
    if tag == _FLOAT_TAG:
        s = value.replace("_", "").lower()
        if s.lstrip("+-") == ".inf":
            return -math.inf if s.startswith("-") else math.inf
        if s == ".nan":
            return math.nan
        return float(s)
    if tag == _BOOL_TAG:
        return value.lower() == "true"
    if tag == _NULL_TAG:
        return None
    raise _NotPlain(tag)  # timestamps, merge keys, ...


def _fast_yaml(text: str):
    """The document from libyaml's events, built here without the node graph and the
    constructor's per-node machinery (several times faster on a large geometry). Only plain
    documents: anything else (tags, anchors and aliases, merge keys, duplicate keys, several
    documents) raises _NotPlain and goes to the full loader, which gives the same value (a
    fuzz test compares them) or the error with its line and column.

    Linear time, and cheap per event: the events are pulled from the parser directly (no
    generator), and a plain scalar's value is resolved once per distinct text (a geometry
    repeats its keys and most of its numbers), so the resolver's regular expressions run
    once per distinct scalar, not once per scalar."""
    loader = _Loader(text)
    resolver = _Loader("")
    memo: dict = {}
    stack = []  # [container, pending key or _NO_KEY]
    root, done = None, False
    no_key = _NotPlain  # a sentinel
    get_event = loader.get_event
    Scalar, MapStart, SeqStart = yaml.ScalarEvent, yaml.MappingStartEvent, yaml.SequenceStartEvent
    MapEnd, SeqEnd, Alias = yaml.MappingEndEvent, yaml.SequenceEndEvent, yaml.AliasEvent
    DocStart, DocEnd = yaml.DocumentStartEvent, yaml.DocumentEndEvent
    try:
        while True:
            ev = get_event()
            if ev is None:
                break
            t = type(ev)
            if t is Scalar:
                if ev.anchor is not None:
                    raise _NotPlain("tag or anchor")
                tag = ev.tag
                value = ev.value
                if tag is None and ev.implicit[0]:
                    try:
                        val = memo[value]
                    except KeyError:
                        val = memo[value] = _plain_scalar(resolver, value)
                elif tag is None:
                    val = value
                else:  # "!" too: the full loader resolves `! 1` (even `! "1"`) to 1
                    raise _NotPlain("tag or anchor")
            elif t is MapStart or t is SeqStart:
                if ev.anchor is not None or ev.tag is not None:
                    raise _NotPlain("tag or anchor")
                stack.append([{} if t is MapStart else [], no_key])
                continue
            elif t is MapEnd or t is SeqEnd:
                val = stack.pop()[0]
            elif t is Alias:
                raise _NotPlain("alias")
            elif t is DocStart:
                if done:
                    raise _NotPlain("several documents")
                continue
            elif t is DocEnd:
                done = True
                continue
            else:  # stream start / end
                continue
            if not stack:
                root = val
                continue
            top = stack[-1]
            c = top[0]
            if type(c) is list:
                c.append(val)
            elif top[1] is no_key:
                if isinstance(val, (dict, list)) or val in c or val == "<<":
                    raise _NotPlain("complex, duplicate or merge key")
                top[1] = val
            else:
                c[top[1]] = val
                top[1] = no_key
    finally:
        loader.dispose()
    return root


_rust_parse_plain_yaml = getattr(_core, "parse_plain_yaml", None)  # absent from an older extension


def _rust_yaml(text: str):
    """The plain document from the extension's YAML reader (yaml-rust2's events, built into Python
    values in Rust: a 10^5-module geometry in about 4 s, two thirds of it yaml-rust2's own
    parse, where _fast_yaml takes 13-30 s). Plain scalars are resolved here, by _plain_scalar,
    once per distinct text, so the values are the full loader's. Raises _NotPlain where the full loader must read the text
    (tags, anchors, merge, duplicate or complex keys, several documents, parse errors), and
    ValueError where the text has what yaml-rust2 (YAML 1.2) and libyaml (YAML 1.1) might read
    differently (tabs, CR, indicator characters such as & * ! ? %, ...: see src/python/yaml.rs),
    for _fast_yaml to read. A fuzz test compares it with the full loader."""
    if _rust_parse_plain_yaml is None:
        raise ValueError("the extension has no YAML reader")
    return _rust_parse_plain_yaml(text, functools.partial(_plain_scalar, _Loader("")), _NotPlain)


def _plain_yaml(text: str):
    """The plain document: the extension's reader, else libyaml's events (_fast_yaml); _NotPlain
    (or a parse error) where the full loader must read it."""
    try:
        return _rust_yaml(text)
    except _NotPlain:
        raise
    except Exception:  # text the Rust reader leaves to libyaml's events (or no Rust reader)
        return _fast_yaml(text)


def _parse_yaml(src: str, text: str):
    try:
        return _plain_yaml(text)
    except (_NotPlain, yaml.YAMLError, TypeError, ValueError, RecursionError):
        pass  # the full loader: the same value, or the error with its position
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        what = "; ".join(s for s in (e.context, e.problem) if s) or str(e)
        raise InputError(f"{src}: malformed YAML{where}: {what}") from None
    except yaml.YAMLError as e:
        raise InputError(f"{src}: malformed YAML: {e}") from None
    except (ValueError, RecursionError) as e:  # an integer of more than 4300 digits, deep nesting
        raise InputError(f"{src}: unreadable YAML: {e}") from None


def _load_document(path):
    """YAML, or JSON for a .json file (YAML is a superset; JSON is also tried for '{...}' files)."""
    src = str(path)
    text = _read_text(path)
    if src.lower().endswith(".json"):
        return _parse_json(src, text)
    try:
        return _parse_yaml(src, text)
    except InputError:
        if text.lstrip().startswith("{"):
            try:
                return json.loads(text, object_pairs_hook=_json_pairs)
            except ValueError:
                pass
        raise


# --------------------------------------------------------------------------
# geometry


def _rotation_stack(o: np.ndarray) -> np.ndarray:
    """R = Rz(c) @ Ry(b) @ Rx(a) for each row [a, b, c] of o, at once (the same floats as
    geometry.rotation_from_orientation, one module at a time)."""
    a, b, c = o[:, 0], o[:, 1], o[:, 2]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    n = len(o)
    z, one = np.zeros(n), np.ones(n)
    rx = np.stack([one, z, z, z, ca, -sa, z, sa, ca], -1).reshape(n, 3, 3)
    ry = np.stack([cb, z, sb, z, one, z, -sb, z, cb], -1).reshape(n, 3, 3)
    rz = np.stack([cc, -sc, z, sc, cc, z, z, z, one], -1).reshape(n, 3, 3)
    return rz @ ry @ rx


class _GeometryReader:
    """A validated document (schema_files.GeometrySchema, one pydantic call for the whole
    file) -> Geometry. What the schema cannot say alone is checked here, vectorised where it
    is per module: orientation xor rotation, orthonormal rotations, resolution lengths,
    bounds, duplicate ids and names, references of alignables and constraints."""

    def __init__(self, src: str):
        self.src = src

    def fail(self, where: str, msg: str):
        raise InputError(f"{self.src}: {where}: {msg}" if where else f"{self.src}: {msg}")

    def rotations(self, entries, labels) -> np.ndarray:
        """(n, 3, 3): each entry's rotation, from its orientation or its (checked) matrix."""
        n = len(entries)
        out = np.empty((n, 3, 3))
        oi, ri = [], []
        for i, e in enumerate(entries):
            has_o, has_r = e.orientation is not None, e.rotation is not None
            if has_o and has_r:
                self.fail(labels(i), "give either 'orientation' or 'rotation', not both")
            if not has_o and not has_r:
                self.fail(labels(i), "missing required key 'orientation' or 'rotation' (exactly one of them)")
            (oi if has_o else ri).append(i)
        if oi:
            out[oi] = _rotation_stack(np.array([entries[i].orientation for i in oi], dtype=np.float64))
        if ri:
            m = np.array([entries[i].rotation for i in ri], dtype=np.float64)
            ortho = np.abs(np.einsum("nki,nkj->nij", m, m) - np.eye(3)).max(axis=(1, 2))
            det = np.linalg.det(m)
            bad = ~(ortho <= ROTATION_TOL) | (np.abs(det - 1.0) > ROTATION_TOL)
            if bad.any():
                k = int(np.argmax(bad))
                if not ortho[k] <= ROTATION_TOL:
                    self.fail(labels(ri[k]),
                              f"rotation is not orthonormal (max |R^T R - 1| = {ortho[k]:.3g} > {ROTATION_TOL:g})")
                self.fail(labels(ri[k]), f"rotation must have determinant +1 (a proper rotation), got {det[k]:.9g}")
            out[ri] = m
        return out

    def bounds(self, where, b, raw):
        if b is None:
            return None
        hint = "{u: [lo, hi], v: [lo, hi]} or {r: [lo, hi], phi: [lo, hi]} (either key alone allowed)"
        cart = [k for k in ("u", "v") if k in raw]
        polar = [k for k in ("r", "phi") if k in raw]
        if cart and polar:
            self.fail(where, f"bounds mixes u/v with r/phi; use {hint}")
        if not cart and not polar:
            if raw:
                self.fail(where, f"bounds has none of the keys u, v, r, phi (found: {_list_names(raw)}); use {hint}")
            return None
        out = {}
        for k in cart or polar:
            if getattr(b, k) is None:
                self.fail(where, f"bounds.{k} must be a list of 2 numbers, got null None")
            lo, hi = getattr(b, k)
            if not lo < hi:
                self.fail(where, f"bounds.{k} must be [lo, hi] with lo < hi, got [{_fmt(lo)}, {_fmt(hi)}]")
            if k == "r" and lo < 0:
                self.fail(where, f"bounds.r lower edge must be >= 0, got {_fmt(lo)}")
            out[k] = (float(lo), float(hi))
        return out

    def modules(self, mods, raw) -> list:
        ids = [m.id for m in mods]
        index, by_name = {}, {}
        for i, mid in enumerate(ids):
            j = index.setdefault(mid, i)
            if j != i:
                self.fail(f"modules[{i}] (id {mid})", f"duplicate module id, also modules[{j}]")

        def label(i):
            return f"modules[{i}] (id {ids[i]})"

        rot = self.rotations(mods, label)
        pos = np.array([m.position for m in mods], dtype=np.float64)
        # resolutions: one array per measurement type, a row per module
        res = [None] * len(mods)
        for meas, k in MEAS_DIM.items():
            rows = [i for i, m in enumerate(mods) if m.measurement == meas]
            if not rows:
                continue
            bad = [i for i in rows if len(mods[i].resolution) != k]
            if bad:
                i, want = bad[0], f"{k} number{'s' if k > 1 else ''}"
                r = raw[i]["resolution"]
                if isinstance(r, (list, tuple)):
                    self.fail(label(i), f"resolution must have {want} for a {meas} module, got {len(r)}")
                self.fail(label(i), f"resolution must be a list of {want} for a {meas} module, got {_typename(r)} {_short(r)}")
            arr = np.array([mods[i].resolution for i in rows], dtype=np.float64)
            for i, row in zip(rows, arr):
                res[i] = row
        seen_bounds: dict = {}  # most modules share a few acceptances: check each once
        out = []
        for i, m in enumerate(mods):
            bounds = None
            if m.bounds is not None:
                b = m.bounds
                rb = raw[i]["bounds"]
                key = (tuple(rb), b.u and tuple(b.u), b.v and tuple(b.v), b.r and tuple(b.r), b.phi and tuple(b.phi))
                if key not in seen_bounds:
                    seen_bounds[key] = self.bounds(label(i), b, rb)
                bounds = seen_bounds[key]
                bounds = None if bounds is None else dict(bounds)
            if m.name is not None:
                j = by_name.setdefault(m.name, i)
                if j != i:
                    self.fail(label(i), f"duplicate module name {m.name!r}, also modules[{j}] (id {ids[j]})")
            out.append(Module(
                id=m.id, position=pos[i], rotation=rot[i], measurement=m.measurement, resolution=res[i],
                x_over_x0=0.0 if m.x_over_x0 is None else m.x_over_x0, bounds=bounds, name=m.name,
            ))  # fmt: skip
        return out

    def alignable(self, i, a, module_ids: dict, dof_memo: dict) -> Alignable:
        mods = a.modules
        if len(mods) == 1 and mods[0] in module_ids:  # the common case, fast
            mods = [mods[0]]
        else:
            where = f"alignables[{i}] (name {a.name!r})"
            seen = set()
            for k, mid in enumerate(mods):
                if mid not in module_ids:
                    self.fail(where, f"modules[{k}]: unknown module id {mid} (known: {_list_names(sorted(module_ids))})")
                if mid in seen:
                    self.fail(where, f"modules[{k}]: module id {mid} listed twice")
                seen.add(mid)
            mods = list(mods)
        if a.dofs is None:
            dofs = list(DOFS)
        else:
            key = tuple(a.dofs)
            if key not in dof_memo:
                dup = [d for d in DOFS if a.dofs.count(d) > 1]
                if dup:
                    self.fail(f"alignables[{i}] (name {a.name!r})", f"dof {dup[0]} listed twice")
                dof_memo[key] = [d for d in DOFS if d in a.dofs]  # canonical order
            dofs = list(dof_memo[key])
        return Alignable(name=a.name, modules=mods, dofs=dofs, frame=a.frame or "local")

    def read(self, doc, default_name: str) -> Geometry:
        if doc is None:
            self.fail("", "empty document; the top level must be a mapping with at least 'modules'")
        if not isinstance(doc, dict):
            self.fail("", f"the top level must be a mapping (name, field, modules, ...), got {_typename(doc)}")
        try:
            g = _schema.GEOMETRY.validate_python(doc)
        except ValidationError as e:
            raise InputError(_schema.geometry_message(self.src, e, doc)) from None
        except (TypeError, ValueError, RecursionError) as e:  # e.g. unhashable keys
            raise InputError(f"{self.src}: not a valid geometry ({type(e).__name__}: {e})") from None
        name = default_name if g.name is None else g.name
        field = None
        if g.field is not None and g.field.type == "constant":
            if g.field.B is None:
                self.fail("field", "missing required key 'B'")
            field = np.array(g.field.B, dtype=np.float64)

        modules = self.modules(g.modules, doc["modules"])
        index = {m.id: i for i, m in enumerate(modules)}

        scatterers = []
        if g.scatterers:
            rot = self.rotations(g.scatterers, lambda i: f"scatterers[{i}]")
            for i, s in enumerate(g.scatterers):
                scatterers.append(Scatterer(
                    position=np.array(s.position, dtype=np.float64), rotation=rot[i], x_over_x0=s.x_over_x0,
                    bounds=self.bounds(f"scatterers[{i}]", s.bounds, doc["scatterers"][i].get("bounds")),
                ))  # fmt: skip

        alignables, names = [], {}
        if g.alignables is None:  # the contract's default: every module its own alignable, all six dofs
            for i, mod in enumerate(modules):
                a = Alignable(name=mod.name or f"mod{mod.id:02d}", modules=[mod.id])
                j = names.setdefault(a.name, i)
                if j != i:
                    self.fail(
                        f"modules[{i}] (id {mod.id})",
                        f"default alignable name {a.name!r} is also that of modules[{j}] (id {modules[j].id}); "
                        "rename a module or list the alignables explicitly",
                    )
                alignables.append(a)
        else:
            dof_memo: dict = {}
            for i, a in enumerate(g.alignables):
                a = self.alignable(i, a, index, dof_memo)
                j = names.setdefault(a.name, i)
                if j != i:
                    self.fail(f"alignables[{i}] (name {a.name!r})", f"duplicate alignable name, also alignables[{j}]")
                alignables.append(a)

        cons = dict(doc.get("constraints") or {})
        if "fix" in cons:
            fix = g.constraints.fix or []
            for k, n in enumerate(fix):
                if n not in names:
                    self.fail(f"constraints.fix[{k}]", f"unknown alignable {n!r} (known: {_list_names(names)})")
            cons["fix"] = list(fix)
        return Geometry(
            name=name, modules=modules, field=field, scatterers=scatterers, alignables=alignables,
            constraints=cons, source=self.src,
        )  # fmt: skip


@contextlib.contextmanager
def _no_gc():
    """The cyclic garbage collector paused while a large document is built and validated.

    Loading 10^5 modules allocates millions of lists and dicts and nothing cyclic; each
    allocation burst triggers a collection that walks the whole (growing) heap, which made
    loading grow faster than linearly. Paused, the time is linear; the previous state is
    restored however the block ends."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def read_geometry(path) -> Geometry:
    """Read a geometry file (YAML, or JSON for ``.json``) and validate it against the contract
    (the typed schema kfalign.schema_files.GeometrySchema, then the cross-checks)."""
    src = str(path)
    with _no_gc():
        doc = _load_document(path)
        return _GeometryReader(src).read(doc, default_name=Path(src).stem)


def _vec(a) -> list:
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def _bounds_to_dict(b):
    return None if b is None else {k: [float(v[0]), float(v[1])] for k, v in b.items()}


def geometry_to_dict(g: Geometry) -> dict:
    """The geometry as plain YAML/JSON data (rotations written as row-major matrices)."""
    modules = []
    for m in g.modules:
        d = {"id": int(m.id)}
        if m.name is not None:
            d["name"] = str(m.name)
        d["position"] = _vec(m.position)
        d["rotation"] = [_vec(r) for r in np.asarray(m.rotation, dtype=np.float64)]
        d["measurement"] = m.measurement
        d["resolution"] = _vec(m.resolution)
        d["x_over_x0"] = float(m.x_over_x0)
        if m.bounds:
            d["bounds"] = _bounds_to_dict(m.bounds)
        modules.append(d)
    out = {
        "name": g.name,
        "field": {"type": "none"} if g.field is None else {"type": "constant", "B": _vec(g.field)},
        "modules": modules,
    }
    if g.scatterers:
        scat = []
        for s in g.scatterers:
            d = {
                "position": _vec(s.position),
                "rotation": [_vec(r) for r in np.asarray(s.rotation, dtype=np.float64)],
                "x_over_x0": float(s.x_over_x0),
            }
            if s.bounds:
                d["bounds"] = _bounds_to_dict(s.bounds)
            scat.append(d)
        out["scatterers"] = scat
    out["alignables"] = [
        {"name": a.name, "modules": [int(m) for m in a.modules], "dofs": list(a.dofs), "frame": a.frame}
        for a in g.alignables
    ]
    if g.constraints:
        out["constraints"] = g.constraints
    return out


def write_geometry(geometry: Geometry, path) -> None:
    """Write YAML (or JSON for a ``.json`` path) that read_geometry reads back exactly."""
    d = geometry_to_dict(geometry)
    if str(path).lower().endswith(".json"):
        text = _json_pretty(d) + "\n"
    else:
        text = yaml.dump(d, Dumper=_Dumper, sort_keys=False, default_flow_style=None, allow_unicode=True, width=100)
    _atomic_write(path, lambda f: f.write(text.encode("utf-8")))


# --------------------------------------------------------------------------
# hits

# the hits table's columns, from their declared schema (schema_files.HIT_COLUMNS)
_REQUIRED_COLUMNS = tuple(c.name for c in _schema.HIT_COLUMNS.values() if c.required)
_INT_COLUMNS = {c.name: np.dtype(c.dtype).type for c in _schema.HIT_COLUMNS.values() if c.dtype != "float64"}
_INT_DEFAULT = {c.name: int(c.default) for c in _schema.HIT_COLUMNS.values() if c.default is not None}
_FLOAT_COLUMNS = ("u", "v", "sigma_u", "sigma_v", "p")


def _int_column(src, name, col, pa, pc):
    """An integer contract column -> numpy of the contract's dtype (None: absent)."""
    target = _INT_COLUMNS[name]
    t = col.type
    if pa.types.is_null(t) and name not in _REQUIRED_COLUMNS:
        return None
    if not pa.types.is_integer(t):
        raise InputError(
            f"{src}: column '{name}' must have an integer type (the contract's {np.dtype(target).name}), found {t}"
        )
    valid = None
    if col.null_count:
        if name in _REQUIRED_COLUMNS:
            row = int(np.argmax(col.is_null().to_numpy(zero_copy_only=False)))
            raise InputError(f"{src}: column '{name}': null at row {row} ({col.null_count} null(s) in all)")
        valid = col.is_valid().to_numpy(zero_copy_only=False)
        col = pc.fill_null(col, 0)
    arr = col.to_numpy()
    src_info, tgt = np.iinfo(arr.dtype), np.iinfo(target)
    bad = np.zeros(len(arr), bool)
    if src_info.min < tgt.min:
        bad |= arr < tgt.min
    if src_info.max > tgt.max:
        bad |= arr > tgt.max
    if bad.any():
        row = int(np.argmax(bad))
        raise InputError(
            f"{src}: column '{name}': value {int(arr[row])} at row {row} does not fit {tgt.dtype.name} "
            f"({int(bad.sum())} such row(s))"
        )
    arr = arr.astype(target, copy=False)
    if valid is not None:
        arr = arr.copy()
        arr[~valid] = _INT_DEFAULT[name]
    return arr


def _float_column(src, name, col, pa, pc):
    """A float contract column -> float64 numpy, nulls -> NaN."""
    t = col.type
    if pa.types.is_null(t):
        return np.full(len(col), np.nan)
    if not (pa.types.is_floating(t) or pa.types.is_integer(t)):
        raise InputError(f"{src}: column '{name}' must have a floating-point (float64) or integer type, found {t}")
    if t != pa.float64():
        col = pc.cast(col, pa.float64(), safe=False)
    if col.null_count:
        col = pc.fill_null(col, np.nan)
    return np.asarray(col.to_numpy(), dtype=np.float64)


def read_hits(path, geometry: Optional[Geometry] = None, strict: bool = False) -> Hits:
    """Read a hits table (Parquet). Types are checked here; values by check_hits.

    A path ending in ``.root`` (or ``FILE.root:TREE``) is read as a ROOT TTree or
    RNTuple through uproot (see _read_hits_root), with the same checks.

    With ``strict`` the values are checked too (against ``geometry`` if given:
    module ids and 2-D measurements) and the first bad row raises InputError.
    """
    if _is_root_path(path):
        return _read_hits_root(path, geometry, strict)
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    src = str(path)
    if not os.path.exists(path):
        raise InputError(f"{src}: file not found")
    if os.path.isdir(path):
        raise InputError(f"{src}: is a directory, not a Parquet file")
    try:
        with pq.ParquetFile(path) as pf:
            schema = pf.schema_arrow
            names = list(schema.names)
            missing = [c for c in _REQUIRED_COLUMNS if c not in names]
            if missing:
                raise InputError(
                    f"{src}: missing required column{'s' if len(missing) > 1 else ''} "
                    f"{', '.join(repr(c) for c in missing)}; columns present: {', '.join(names) or '(none)'}"
                )
            present = [c for c in Hits.COLUMNS if c in names]
            for c in present:
                if names.count(c) > 1:
                    raise InputError(f"{src}: column '{c}' appears {names.count(c)} times")
            # check the declared types before reading any data
            for c in present:
                t = schema.field(c).type
                if pa.types.is_dictionary(t):
                    t = t.value_type
                ok = (
                    pa.types.is_integer(t) or (pa.types.is_null(t) and c not in _REQUIRED_COLUMNS)
                    if c in _INT_COLUMNS
                    else pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_null(t)
                )
                if not ok:
                    want = (
                        f"an integer type (the contract's {np.dtype(_INT_COLUMNS[c]).name})"
                        if c in _INT_COLUMNS
                        else "a floating-point (float64) or integer type"
                    )
                    raise InputError(f"{src}: column '{c}' must have {want}, found {schema.field(c).type}")
            table = pf.read(columns=present)
    except InputError:
        raise
    except (OSError, pa.ArrowException, ValueError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{src}: not a readable Parquet file ({msg})") from None

    cols = {}
    for c in present:
        col = table.column(c)
        if pa.types.is_dictionary(col.type):
            col = col.cast(col.type.value_type)
        cols[c] = (_int_column if c in _INT_COLUMNS else _float_column)(src, c, col, pa, pc)
    hits = Hits(**{c: cols.get(c) for c in Hits.COLUMNS}, source=src)
    if strict:
        _raise_first_problem(hits, geometry, src)
    return hits


_ROOT_PATH_RE = re.compile(r"^(?P<file>.*\.root):(?P<tree>[^:]+)$", re.IGNORECASE)


def _is_root_path(path) -> bool:
    s = os.fspath(path) if isinstance(path, os.PathLike) else path
    return isinstance(s, str) and (s.lower().endswith(".root") or bool(_ROOT_PATH_RE.match(s)))


def _root_tables(f) -> dict:
    """path in the file -> classname, for every TTree and RNTuple (all directories, newest cycle)."""
    out = {}
    for k, cls in f.classnames(recursive=True, cycle=False).items():
        if cls in ("TTree", "TNtuple", "TNtupleD") or cls.split("::")[-1] == "RNTuple":
            out[k] = cls
    return out


def _root_column_type(obj, kind: str):
    """(numpy dtype or None, ROOT type name) of one branch (TTree) or field (RNTuple), before reading
    any data; None: not one plain number per entry (a jagged, fixed-size-array, string or object column)."""
    if kind == "TTree":
        interp = obj.interpretation
        dt = getattr(interp, "to_dtype", None)
        typename = getattr(obj, "typename", type(interp).__name__)
        if type(interp).__name__ == "AsDtype" and dt is not None and dt.shape == () and dt.kind in "biuf":
            return np.dtype(dt), typename
        return None, typename
    typename = getattr(obj, "typename", "?")
    try:
        import awkward as ak

        form = obj.to_akform()
        if isinstance(form, tuple):
            form = form[0]
        while isinstance(form, ak.forms.RecordForm) and len(form.contents) == 1:
            form = form.contents[0]
        if isinstance(form, ak.forms.NumpyForm) and not form.inner_shape:
            dt = ak.types.numpytype.primitive_to_dtype(form.primitive)
            if dt.kind in "biuf":
                return np.dtype(dt), typename
    except Exception:  # an unknown form: decided from the data read below
        return np.dtype(object), typename
    return None, typename


def _read_hits_root(path, geometry: Optional[Geometry], strict: bool) -> Hits:
    """The hits table from a ROOT file: ``FILE.root`` (the file's single TTree or RNTuple; an error
    lists them if there are several) or ``FILE.root:NAME`` (NAME may include directories, "dir/hits").
    Its branches (fields) carry the contract's column names, one number per entry; the type and value
    checks and their messages are those of the Parquet reader."""
    import pyarrow as pa
    import pyarrow.compute as pc

    src = str(os.fspath(path))
    m = _ROOT_PATH_RE.match(src)
    file, name = (m.group("file"), m.group("tree")) if m and not src.lower().endswith(".root") else (src, None)
    if not os.path.exists(file):
        raise InputError(f"{file}: file not found")
    if os.path.isdir(file):
        raise InputError(f"{file}: is a directory, not a ROOT file")
    try:
        import uproot
    except ImportError:
        raise InputError(f"{src}: reading ROOT files needs the 'uproot' package (pip install uproot awkward)") from None
    try:
        f = uproot.open(file)
    except Exception as e:  # uproot raises ValueError, OSError, struct.error, ... for what is not ROOT
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{file}: not a readable ROOT file ({msg})") from None
    try:
        with f:
            tables = _root_tables(f)
            if name is None:
                if len(tables) != 1:
                    what = (f"{len(tables)} TTrees/RNTuples ({_list_names(sorted(tables))}); name one as {file}:NAME"
                            if tables else f"no TTree or RNTuple (keys: {_list_names(f.keys(cycle=False)) or '(none)'})")
                    raise InputError(f"{file}: {what}")
                name = next(iter(tables))
            elif name.split(";")[0] not in tables:
                raise InputError(f"{file}: no TTree or RNTuple named {name!r}; "
                                 f"those in the file: {_list_names(sorted(tables)) or '(none)'}")
            tree = f[name]
            kind = "TTree" if tables[name.split(";")[0]] in ("TTree", "TNtuple", "TNtupleD") else "RNTuple"
            if kind == "TTree":
                objs = {b.name: b for b in tree.branches}
            else:
                objs = {fl.name: fl for fl in tree.fields}
            names = list(objs)
            missing = [c for c in _REQUIRED_COLUMNS if c not in names]
            if missing:
                raise InputError(
                    f"{src}: missing required column{'s' if len(missing) > 1 else ''} "
                    f"{', '.join(repr(c) for c in missing)} (not {'branches' if len(missing) > 1 else 'a branch'} of {kind} {name!r}); "
                    f"branches present: {', '.join(names) or '(none)'}"
                )
            present = [c for c in Hits.COLUMNS if c in names]
            types = {}
            for c in present:  # the declared types before reading any data
                dt, typename = _root_column_type(objs[c], kind)
                if dt is None:
                    raise InputError(f"{src}: column '{c}' (branch of {kind} {name!r}) must hold one number per "
                                     f"entry, found {typename}")
                types[c] = dt
                if dt != np.dtype(object):
                    _check_root_type(src, c, pa.from_numpy_dtype(dt), pa)
            arrays = tree.arrays(present, library="np")
    except InputError:
        raise
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{src}: not a readable ROOT file ({msg})") from None

    cols = {}
    for c in present:
        arr = np.asarray(arrays[c])
        if arr.ndim != 1 or arr.dtype.kind not in "biuf":
            raise InputError(f"{src}: column '{c}' (branch of {kind} {name!r}) must hold one number per entry, "
                             f"found an array of {arr.dtype} with shape {arr.shape}")
        col = pa.array(arr.astype(arr.dtype.newbyteorder("="), copy=False))
        _check_root_type(src, c, col.type, pa)
        cols[c] = (_int_column if c in _INT_COLUMNS else _float_column)(src, c, col, pa, pc)
    hits = Hits(**{c: cols.get(c) for c in Hits.COLUMNS}, source=src)
    if strict:
        _raise_first_problem(hits, geometry, src)
    return hits


def _check_root_type(src, c, t, pa) -> None:
    """The Parquet reader's declared-type check and message for one column."""
    ok = pa.types.is_integer(t) if c in _INT_COLUMNS else pa.types.is_floating(t) or pa.types.is_integer(t)
    if not ok:
        want = (f"an integer type (the contract's {np.dtype(_INT_COLUMNS[c]).name})" if c in _INT_COLUMNS
                else "a floating-point (float64) or integer type")
        raise InputError(f"{src}: column '{c}' must have {want}, found {t}")


def module_planes(geometry: Geometry, module: np.ndarray):
    """(plane, known): each module id's index in geometry.modules (0 where unknown), and
    whether the geometry has it. A table lookup where the ids are dense enough, else a
    binary search."""
    ids = np.fromiter((m.id for m in geometry.modules), dtype=np.int64, count=len(geometry.modules))
    mod = np.asarray(module).astype(np.int64, copy=False)
    if len(ids) == 0:
        return np.zeros(len(mod), np.int64), np.zeros(len(mod), bool)
    lo, hi = int(ids.min()), int(ids.max())
    if lo >= 0 and hi < 4 * len(ids) + 4096:
        lut = np.full(hi + 2, -1, np.int64)
        lut[ids] = np.arange(len(ids))
        # out-of-range ids read the -1 in the last slot
        plane = lut[np.where((mod >= 0) & (mod <= hi), mod, hi + 1)]
        known = plane >= 0
        return np.maximum(plane, 0), known
    sort_ids = np.argsort(ids)
    pos = np.clip(np.searchsorted(ids[sort_ids], mod), 0, len(ids) - 1)
    known = ids[sort_ids][pos] == mod
    return np.where(known, sort_ids[pos], 0).astype(np.int64), known


def _hit_checks(hits: Hits, geometry: Optional[Geometry], dup_first=None):
    """The value checks as (bad-row mask, reason(row) -> str) pairs, all vectorised.
    dup_first: the duplicates' earlier rows from `group_hits`, where already known."""
    checks = []
    dim = None
    if geometry is not None:
        plane, known = module_planes(geometry, hits.module)
        dims = np.array([m.dim for m in geometry.modules], dtype=np.int8)
        dim = np.where(known, dims[plane], 0)
        checks.append((~known, lambda i: f"module {int(hits.module[i])} is not in the geometry"))
    for c in _schema.HIT_COLUMNS.values():  # each column's declared range, on the whole column
        name, x = c.name, getattr(hits, c.name)
        fmt = _fmt if c.dtype == "float64" else int
        if c.finite:
            checks.append((~np.isfinite(x), lambda i, x=x, name=name: f"{name} must be finite, got {_fmt(x[i])}"))
        if name == "v" and dim is not None:
            checks.append(((dim == 2) & ~np.isfinite(x),
                           lambda i, x=x: f"v must be finite for a pixel module, got {_fmt(x[i])}"))
        bad = None
        if c.values is not None:
            bad = ~np.isin(x, c.values)
        elif c.gt is not None:
            bad = x <= c.gt
        elif c.ge is not None:
            bad = x < c.ge
        if bad is not None:
            checks.append((bad, lambda i, x=x, c=c, fmt=fmt: f"{c.name} {c.words()}, got {fmt(x[i])}"))
        if c.dtype == "float64" and not c.finite and (c.gt is not None or c.ge is not None):
            checks.append((np.isposinf(x), lambda i, x=x, name=name: f"{name} must be finite, got {_fmt(x[i])}"))
    dup, first = _duplicate_rows(hits, dup_first)
    checks.append((dup, lambda i: f"duplicate hit: same event, track and module as row {int(first[i])} "
                              "(a track has one measurement per module)"))
    return checks


def _duplicate_rows(hits: Hits, first=None):
    """(mask of the rows whose (event, track, module) an earlier row has, that earlier row
    for each row; the row itself where none): the core's grouping by track, linear on a
    table sorted by track (`first`: its duplicate_first, where already known)."""
    n = len(hits)
    if n < 2:
        return np.zeros(n, bool), np.arange(n)
    if first is None:
        _, _, first = group_hits(hits)
    dup = first >= 0
    return dup, np.where(dup, first, np.arange(n))


def group_hits(hits: Hits):
    """(order, starts, duplicate_first) of `_core.group_hits`: the rows sorted by (event,
    track) (stable), the first sorted row of each track, and per row the earliest row of
    its track with the same module (-1: none)."""
    # contiguous and aligned (a table from Dask or Arrow buffers may be neither)
    i64 = lambda a: np.require(a, dtype=np.int64, requirements=["C", "A"])  # noqa: E731
    return _core.group_hits(i64(hits.event), i64(hits.track), i64(hits.module))


def _row_label(hits: Hits, i: int) -> str:
    return f"row {i} (event {int(hits.event[i])}, track {int(hits.track[i])}, module {int(hits.module[i])})"


def check_hits(hits: Hits, geometry: Optional[Geometry] = None, limit: Optional[int] = None) -> list:
    """Value checks of a hits table: a list of (row index, reason), ordered by row.

    A row may appear more than once (one entry per problem). Without a geometry
    the module ids and the 2-D-ness of measurements are not checked. ``limit``
    caps the number of entries built (the checks themselves are vectorised).
    """
    rows, kinds = [], []
    checks = _hit_checks(hits, geometry)
    for k, (mask, _) in enumerate(checks):
        r = np.flatnonzero(mask)
        if len(r):
            rows.append(r)
            kinds.append(np.full(len(r), k, np.int32))
    if not rows:
        return []
    rows, kinds = np.concatenate(rows), np.concatenate(kinds)
    order = np.lexsort((kinds, rows))
    if limit is not None:
        order = order[:limit]
    return [(int(rows[o]), f"{_row_label(hits, rows[o])}: {checks[kinds[o]][1](rows[o])}") for o in order]


def bad_hits_mask(hits: Hits, geometry: Optional[Geometry] = None, dup_first=None) -> np.ndarray:
    """Boolean mask of the rows check_hits would report (vectorised; builds no messages).
    dup_first: `group_hits`'s third array, where the caller has it."""
    bad = np.zeros(len(hits), bool)
    for mask, _ in _hit_checks(hits, geometry, dup_first):
        bad |= mask
    return bad


def hit_problem(hits: Hits, geometry: Optional[Geometry], row: int) -> Optional[str]:
    """The first problem of one row (as check_hits words it), or None. For many rows use
    hit_problems: this runs every check over the whole table."""
    return hit_problems(hits, geometry, [row])[0]


def hit_problems(hits: Hits, geometry: Optional[Geometry], rows) -> list:
    """The first problem of each of ``rows`` (as check_hits words it; None for a good row):
    the checks run once over the table, whatever the number of rows asked about."""
    rows = np.asarray(rows, dtype=np.int64).reshape(-1)
    checks = _hit_checks(hits, geometry)
    which = np.full(len(rows), -1, np.int64)
    for k in range(len(checks) - 1, -1, -1):
        which[checks[k][0][rows]] = k
    return [None if k < 0 else f"{_row_label(hits, int(r))}: {checks[k][1](int(r))}" for r, k in zip(rows, which)]


def _raise_first_problem(hits: Hits, geometry: Optional[Geometry], src: str) -> None:
    n_bad = int(bad_hits_mask(hits, geometry).sum())
    if not n_bad:
        return
    _, reason = check_hits(hits, geometry, limit=1)[0]
    more = f" (and {n_bad - 1} more bad row{'s' if n_bad > 2 else ''})" if n_bad > 1 else ""
    raise InputError(f"{src}: {reason}{more}")


def write_hits(hits: Hits, path) -> None:
    """Write the hits table as Parquet with the contract's types.

    Optional columns are written only when they carry information (sigma_u,
    sigma_v, p: any value not NaN; q: any nonzero; vertex: any not -1).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {
        "event": pa.array(np.asarray(hits.event, np.int64), pa.int64()),
        "track": pa.array(np.asarray(hits.track, np.int64), pa.int64()),
        "module": pa.array(np.asarray(hits.module, np.int32), pa.int32()),
        "u": pa.array(np.asarray(hits.u, np.float64), pa.float64()),
        "v": pa.array(np.asarray(hits.v, np.float64), pa.float64()),
    }
    for name in ("sigma_u", "sigma_v", "p"):
        x = np.asarray(getattr(hits, name), np.float64)
        if (~np.isnan(x)).any():
            cols[name] = pa.array(x, pa.float64())
    if (hits.q != 0).any():
        cols["q"] = pa.array(np.asarray(hits.q, np.int8), pa.int8())
    if (hits.vertex != -1).any():
        cols["vertex"] = pa.array(np.asarray(hits.vertex, np.int64), pa.int64())
    table = pa.table(cols)
    _atomic_write(path, lambda f: pq.write_table(table, f))


# --------------------------------------------------------------------------
# alignment constants


class _ConstantsChecker:
    """A constants document -> its checked content: the types and ranges from the typed schema
    (kfalign.schema_files.ConstantsSchema, one pydantic call), then what it cannot say alone:
    the parameters' names against the alignables, the covariance's shape, symmetry and
    variances."""

    def __init__(self, src):
        self.src = src

    def fail(self, where, msg):
        raise InputError(f"{self.src}: {where}: {msg}" if where else f"{self.src}: {msg}")

    def check(self, doc) -> dict:
        if not isinstance(doc, dict):
            self.fail("", f"the top level must be a mapping, got {_typename(doc)}")
        try:
            c = _schema.CONSTANTS.validate_python(doc)
        except ValidationError as e:
            raise InputError(_schema.constants_message(self.src, e, doc)) from None
        except (TypeError, ValueError, RecursionError) as e:
            raise InputError(f"{self.src}: not valid alignment constants ({type(e).__name__}: {e})") from None

        def dofs(d) -> dict:
            return {dof: (0.0 if getattr(d, dof) is None else getattr(d, dof)) for dof in DOFS}

        alignables = {name: {"delta": dofs(e.delta), "error": None if e.error is None else dofs(e.error)}
                      for name, e in c.alignables.items()}
        params = c.parameters or []
        seen = {}
        for k, p in enumerate(params):
            where = f"parameters[{k}]"
            if "." not in p:
                self.fail(where, f"must be a string 'alignable.dof', got {_short(p)}")
            name, dof = p.rsplit(".", 1)
            if dof not in DOFS:
                self.fail(where, f"unknown dof {dof!r} in {p!r}; valid: {', '.join(DOFS)}")
            if name not in alignables:
                self.fail(where, f"unknown alignable {name!r} in {p!r} (not under 'alignables')")
            if p in seen:
                self.fail(where, f"{p!r} listed twice, also parameters[{seen[p]}]")
            seen[p] = k

        cov = c.covariance
        if cov is not None:
            if c.parameters is None:
                self.fail("covariance", "is given but 'parameters' (the names of its rows) is missing")
            n = len(params)
            if len(cov) != n:
                self.fail("covariance", f"must be a {n}x{n} matrix (one row per parameter), got {len(cov)} rows")
            for i, row in enumerate(cov):
                if len(row) != n:
                    self.fail(f"covariance[{i}]", f"must be a row of {n} numbers (one per parameter), got {len(row)} values")
            cov = np.array(cov, dtype=np.float64).reshape(n, n)
            asym = np.abs(cov - cov.T)
            scale = float(np.max(np.abs(cov))) if n else 0.0
            if n and float(asym.max()) > 1e-9 * scale:
                i, j = np.unravel_index(int(np.argmax(asym)), asym.shape)
                self.fail(
                    "covariance",
                    f"is not symmetric: [{i}][{j}] = {_fmt(cov[i, j])} but [{j}][{i}] = {_fmt(cov[j, i])} "
                    f"({params[i]} / {params[j]})",
                )
            neg = np.flatnonzero(np.diag(cov) < 0)
            if len(neg):
                i = int(neg[0])
                self.fail(f"covariance[{i}][{i}]", f"variance of {params[i]} must be >= 0, got {_fmt(cov[i, i])}")
        geo = None if c.geometry is None else {"name": c.geometry.name, "digest": c.geometry.digest}
        out = {"format": CONSTANTS_FORMAT, "alignables": alignables, "parameters": list(params), "covariance": cov,
               "geometry": geo}
        if doc.get("gauge") is not None:  # extension: the gauge the alignment was solved in (kfalign.compare)
            out["gauge"] = doc["gauge"]
        return out


def read_constants(path) -> dict:
    """Read alignment constants (JSON).

    Returns ``{"format", "alignables": {name: {"delta": {dof: float}, "error":
    {dof: float} or None}}, "parameters": [str], "covariance": ndarray or None}``.
    All six dofs are present in delta (missing ones read as 0) and in error
    when the file has one (missing ones read as 0); error is None when the file
    omits it (a file that only describes a misalignment).
    """
    src = str(path)
    doc = _parse_json(src, _read_text(path))
    return _ConstantsChecker(src).check(doc)


def _dof_values(where, x, path):
    """Accept {dof: value} or a sequence of 6 values in the order Tx..Rz."""
    if x is None:
        return None
    if isinstance(x, dict):
        return {k: (float(v) if _is_number(v) or isinstance(v, np.number) else v) for k, v in x.items()}
    arr = np.asarray(x, dtype=np.float64).ravel()
    if arr.shape != (len(DOFS),):
        raise InputError(f"{path}: {where}: expected {len(DOFS)} values ({', '.join(DOFS)}), got {arr.size}")
    return dict(zip(DOFS, (float(v) for v in arr)))


def write_constants(path, alignables: dict, parameters=None, covariance=None, geometry=None, gauge=None,
                    errors=None) -> None:
    """Write alignment constants (JSON), atomically (temporary file + os.replace).

    ``alignables``: {name: {"delta": {dof: value} or 6 values, "error": likewise
    or None/absent}}. The data are validated as read_constants would, so what is
    written can be read back; every dof is written (missing ones as 0).
    ``geometry``: optional {name, digest} of the nominal geometry (kfalign.digests).
    ``gauge``: the record of the constraints the alignment was solved in
    (kfalign.compare.gauge_record), written under the key ``gauge`` (an extension).
    ``errors``: which errors the alignment computed, "all", "selected" (the alignables
    without them have no 'error') or "none", written under the key ``errors`` (an extension).
    """
    src = str(path)
    if errors is not None and errors not in ("all", "selected", "none"):
        raise InputError(f"{src}: errors must be 'all', 'selected' or 'none', got {errors!r}")
    al = {}
    for name, entry in alignables.items():
        if not isinstance(entry, dict):
            raise InputError(f"{src}: alignables.{name}: expected a mapping with 'delta' and 'error'")
        d = {"delta": _dof_values(f"alignables.{name}.delta", entry.get("delta"), src)}
        err = _dof_values(f"alignables.{name}.error", entry.get("error"), src)
        if err is not None:
            d["error"] = err
        al[str(name)] = d
    doc = {"format": CONSTANTS_FORMAT, "alignables": al}
    if parameters is not None:
        doc["parameters"] = [str(p) for p in parameters]
    if covariance is not None:
        doc["covariance"] = np.asarray(covariance, dtype=np.float64).tolist()
    if geometry is not None:
        doc["geometry"] = geometry
    checked = _ConstantsChecker(src).check(doc)
    out = {
        "format": CONSTANTS_FORMAT,
        "alignables": {
            n: ({"delta": e["delta"]} if e["error"] is None else {"delta": e["delta"], "error": e["error"]})
            for n, e in checked["alignables"].items()
        },
    }
    if parameters is not None:
        out["parameters"] = checked["parameters"]
    if checked["covariance"] is not None:
        out["covariance"] = checked["covariance"].tolist()
    if checked["geometry"] is not None:
        out["geometry"] = {k: v for k, v in checked["geometry"].items() if v is not None}
    if gauge is not None:
        out["gauge"] = gauge
    if errors is not None:
        out["errors"] = errors
    text = _json_pretty(out) + "\n"
    _atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def concat_hits(parts):
    """One Hits table of several (the rows of each in turn), its source naming them all."""
    cols = ("event", "track", "module", "u", "v", "sigma_u", "sigma_v", "p", "q", "vertex")
    return Hits(**{c: np.concatenate([getattr(h, c) for h in parts]) for c in cols},
                source=", ".join(h.source or "hits" for h in parts))
