"""The typed schema of the contract's files (shared spec/formats.md), in pydantic v2.

One model per entry of the geometry file (:class:`GeometrySchema`: modules, scatterers,
alignables, field, constraints) and of the alignment constants (:class:`ConstantsSchema`),
and a declarative per-column schema of the hits table (:data:`HIT_COLUMNS`). Each value
has a type and a range here; what a model cannot say alone (a resolution's length against
its module's measurement, a rotation's orthonormality, references between entries,
duplicates) is checked by the readers in kfalign.io, vectorised over all modules at once.

Values are strict: a number must be a number (``0.01``, not ``"0.01"``; kfalign's YAML
loader reads YAML 1.1 forms such as ``1e-3`` as numbers), an integer an integer (not
``1.5`` or ``true``), NaN and infinities are refused. Unknown keys are ignored (the
contract lets files carry more). A :class:`pydantic.ValidationError` becomes one
:class:`InputError` through :func:`geometry_message` / :func:`constants_message`, naming the
file, the entry and the key, the bad value and what was expected, e.g.::

    geom.yaml: modules[2] (id 7): resolution[0] must be > 0, got -0.01
    consts.json: alignables.mod03.error.Tx: an error must be >= 0, got -1.0

The whole list of modules is validated in one call (pydantic-core, in Rust): about a
microsecond per module, so 10^5 modules are checked in a fraction of a second.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal, Optional

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, StrictStr, TypeAdapter

from .geometry import DOFS, MEASUREMENTS

__all__ = [
    "ModuleSchema",
    "ScattererSchema",
    "BoundsSchema",
    "FieldSchema",
    "AlignableFileSchema",
    "ConstraintsFileSchema",
    "GeometrySchema",
    "DeltaSchema",
    "ErrorSchema",
    "ConstantsEntrySchema",
    "ConstantsGeometrySchema",
    "ConstantsSchema",
    "HitColumn",
    "HIT_COLUMNS",
    "FIELD_TYPES",
    "FRAMES",
    "CONSTANTS_FORMAT",
    "geometry_message",
    "constants_message",
]

CONSTANTS_FORMAT = "alignment-constants/1"
FIELD_TYPES = ("none", "constant")
FRAMES = ("local", "global")
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
DIGEST_PATTERN = r"^sha256:[0-9a-f]{64}$"


def _one_to_list(x):
    """A scalar resolution (1-D measurements) -> a list of one value (its key stays 'resolution')."""
    return x if isinstance(x, (list, tuple, dict)) else [x]


Num = Annotated[float, Field(strict=True, allow_inf_nan=False)]
PosNum = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
NonNegNum = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)]
Vec3 = Annotated[list[Num], Field(min_length=3, max_length=3)]
Pair = Annotated[list[Num], Field(min_length=2, max_length=2)]
Matrix3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]
ModuleId = Annotated[int, Field(strict=True, ge=INT32_MIN, le=INT32_MAX)]
Dof = Literal[DOFS]  # type: ignore[valid-type]


class _FileModel(BaseModel):
    # extra keys are the contract's allowance ("anything may be added"), not errors
    model_config = ConfigDict(extra="ignore", strict=True, validate_default=False)


class BoundsSchema(_FileModel):
    """Acceptance: {u, v} (mm) or {r (mm, lo >= 0), phi (rad)}, each [lo, hi] with lo < hi."""

    u: Optional[Pair] = None
    v: Optional[Pair] = None
    r: Optional[Pair] = None
    phi: Optional[Pair] = None


class ModuleSchema(_FileModel):
    """One sensor plane. Exactly one of orientation / rotation; len(resolution) = the measurement's dimension."""

    id: ModuleId
    position: Vec3
    orientation: Optional[Vec3] = None
    rotation: Optional[Matrix3] = None
    measurement: Literal[MEASUREMENTS]  # type: ignore[valid-type]
    resolution: Annotated[list[PosNum], BeforeValidator(_one_to_list)]  # its length: checked against the measurement
    x_over_x0: Optional[NonNegNum] = None
    bounds: Optional[BoundsSchema] = None
    name: Optional[StrictStr] = None


class ScattererSchema(_FileModel):
    """A material plane without measurement."""

    position: Vec3
    orientation: Optional[Vec3] = None
    rotation: Optional[Matrix3] = None
    x_over_x0: NonNegNum
    bounds: Optional[BoundsSchema] = None


class FieldSchema(_FileModel):
    type: Literal[FIELD_TYPES]  # type: ignore[valid-type]
    B: Optional[Vec3] = None  # tesla; required for type constant


class AlignableFileSchema(_FileModel):
    name: Annotated[StrictStr, Field(min_length=1)]
    modules: Annotated[list[StrictInt], Field(min_length=1)]
    dofs: Optional[list[Dof]] = None
    frame: Optional[Literal[FRAMES]] = None  # type: ignore[valid-type]


class ConstraintsFileSchema(_FileModel):
    # further kinds (lagrange, survey) are the align config's (kfalign.schema); kept as given
    model_config = ConfigDict(extra="allow", strict=True)
    fix: Optional[list[StrictStr]] = None


class GeometrySchema(_FileModel):
    """The geometry file's top level. ``modules`` is validated as one list, in one call."""

    name: Optional[StrictStr] = None
    field: Optional[FieldSchema] = None
    modules: Annotated[list[ModuleSchema], Field(min_length=1)]
    scatterers: Optional[list[ScattererSchema]] = None
    alignables: Optional[Annotated[list[AlignableFileSchema], Field(min_length=1)]] = None
    constraints: Optional[ConstraintsFileSchema] = None


# -- alignment constants


class DeltaSchema(_FileModel):
    """{dof: value}; a missing dof reads as 0; a key that is not a dof is an error."""

    model_config = ConfigDict(extra="forbid", strict=True)
    Tx: Optional[Num] = None
    Ty: Optional[Num] = None
    Tz: Optional[Num] = None
    Rx: Optional[Num] = None
    Ry: Optional[Num] = None
    Rz: Optional[Num] = None


class ErrorSchema(DeltaSchema):
    Tx: Optional[NonNegNum] = None
    Ty: Optional[NonNegNum] = None
    Tz: Optional[NonNegNum] = None
    Rx: Optional[NonNegNum] = None
    Ry: Optional[NonNegNum] = None
    Rz: Optional[NonNegNum] = None


class ConstantsEntrySchema(_FileModel):
    delta: DeltaSchema
    error: Optional[ErrorSchema] = None


class ConstantsGeometrySchema(_FileModel):
    name: Optional[StrictStr] = None
    digest: Annotated[StrictStr, Field(pattern=DIGEST_PATTERN)]


class ConstantsSchema(_FileModel):
    """The constants file. ``parameters`` name the rows of ``covariance`` (n x n, symmetric, diag >= 0)."""

    format: Literal[CONSTANTS_FORMAT]  # type: ignore[valid-type]
    alignables: dict[StrictStr, ConstantsEntrySchema]
    parameters: Optional[list[StrictStr]] = None
    covariance: Optional[list[list[Num]]] = None
    geometry: Optional[ConstantsGeometrySchema] = None
    gauge: Any = None  # an extension (kfalign.compare), kept as given


# -- hits table: per-column schema, checked vectorised by kfalign.io


class HitColumn(BaseModel):
    """One column of the hits table: its contract dtype, whether it is required, the value
    an absent optional column reads as, and its range. kfalign.io checks the declared
    Parquet/ROOT type against ``dtype`` before reading and the range on the whole column at
    once (numpy), so a bad row costs nothing until its message is asked for."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    name: str
    dtype: Literal["int8", "int32", "int64", "float64"]
    required: bool = False
    default: Optional[float] = None  # an absent optional column: NaN for floats where None
    finite: bool = False  # NaN and infinities refused
    gt: Optional[float] = None  # values must be > gt (NaN: absent, allowed)
    ge: Optional[float] = None  # values must be >= ge
    values: Optional[tuple[int, ...]] = None  # the only values allowed
    rule: Optional[str] = None  # the range in words, for messages (default: from gt / ge / values)

    def words(self) -> str:
        if self.rule:
            return self.rule
        if self.values is not None:
            return "must be " + ", ".join(str(v) for v in self.values)
        if self.gt is not None:
            return f"must be > {self.gt:g}"
        return f"must be >= {self.ge:g}"


HIT_COLUMNS = {
    c.name: c
    for c in (
        HitColumn(name="event", dtype="int64", required=True),
        HitColumn(name="track", dtype="int64", required=True),
        HitColumn(name="module", dtype="int32", required=True),
        HitColumn(name="u", dtype="float64", required=True, finite=True),
        HitColumn(name="v", dtype="float64", required=True),  # NaN for 1-D measurements; finite on 2-D modules
        HitColumn(name="sigma_u", dtype="float64", gt=0.0),
        HitColumn(name="sigma_v", dtype="float64", gt=0.0),
        HitColumn(name="p", dtype="float64", gt=0.0),
        HitColumn(name="q", dtype="int8", default=0, values=(-1, 0, 1), rule="must be -1, 0 or 1"),
        HitColumn(name="vertex", dtype="int64", default=-1, ge=-1, rule="must be >= 0 or -1 (none)"),
    )
}

GEOMETRY = TypeAdapter(GeometrySchema)
CONSTANTS = TypeAdapter(ConstantsSchema)


# ---------------------------------------------------------------------------------------------
# messages: a pydantic error -> the reader's one line


def _typename(x) -> str:
    return {dict: "mapping", list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(x), type(x).__name__
    )


def _short(x, limit: int = 60) -> str:
    s = repr(x)
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _got(x) -> str:
    return f"{_typename(x)} {_short(x)}"


def _fits(x) -> str:
    """An integer too large for a float64 is refused as a number: say why."""
    return " that fits a float64" if isinstance(x, int) and not isinstance(x, bool) else ""


def _num(x) -> str:
    try:
        return repr(float(x))
    except (TypeError, ValueError):
        return _short(x)


def _key(loc) -> str:
    out = ""
    for p in loc:
        if isinstance(p, int):
            out += f"[{p}]"
        elif p.startswith("function-"):
            continue
        else:
            out += ("." if out else "") + p
    return out


def _get(doc, loc):
    """The raw value at loc (None where the path does not exist)."""
    x = doc
    for p in loc:
        if isinstance(p, str) and p.startswith("function-"):
            continue
        try:
            x = x[p]
        except (KeyError, IndexError, TypeError):
            return None
    return x


_CHOICES = {"measurement": ("measurement type", MEASUREMENTS), "type": ("field type", FIELD_TYPES),
            "frame": ("frame", FRAMES)}
_BOUNDS_HINT = "{u: [lo, hi], v: [lo, hi]} or {r: [lo, hi], phi: [lo, hi]} (either key alone allowed)"


def _lengths(loc, key: str, leaf: str, x) -> str:
    """What a list-valued key must be, and what it got."""
    if leaf == "rotation" and not isinstance(loc[-1], int):
        got = f"{len(x)} rows" if isinstance(x, (list, tuple)) else _got(x)
        return f"{key} must be a 3x3 matrix (a list of 3 rows of 3 numbers), got {got}"
    n = 2 if leaf in ("u", "v", "r", "phi") else 3
    got = f"{len(x)} values" if isinstance(x, (list, tuple)) else _got(x)
    return f"{key} must be a list of {n} numbers, got {got}"


def _geometry_phrase(err: dict, loc: tuple, key: str, doc) -> str:
    t, x, ctx = err["type"], err["input"], err.get("ctx") or {}
    names = [p for p in loc if isinstance(p, str)]
    leaf = names[-1] if names else ""
    if t == "missing":
        return f"missing required key {leaf!r}"
    if t in ("float_type", "float_parsing"):
        return f"{key} must be a number{_fits(x)}, got {_got(x)}"
    if t == "finite_number":
        return f"{key} must be finite, got {_num(x)}"
    if t == "greater_than":
        return f"{key} must be > {ctx.get('gt'):g}, got {_num(x)}"
    if t == "greater_than_equal":
        if leaf == "id":
            return f"id {x} does not fit the hits table's int32 module column"
        return f"{key} must be >= {ctx.get('ge'):g}, got {_num(x)}"
    if t == "less_than_equal" and leaf == "id":
        return f"id {x} does not fit the hits table's int32 module column"
    if t in ("int_type", "int_from_float", "int_parsing"):
        if names == ["alignables", "modules"] and isinstance(loc[-1], int):
            return f"{key} must be an integer module id, got {_got(x)}"
        return f"{key} must be an integer, got {_got(x)}"
    if t == "literal_error":
        if leaf == "dofs":
            return f"{key}: unknown dof {_short(x)}; valid: {', '.join(DOFS)}"
        what, valid = _CHOICES.get(leaf, (leaf, ()))
        return f"unknown {what} {_short(x)}; valid: {', '.join(valid)}"
    if t in ("string_type", "string_sub_type"):
        if names[:2] == ["constraints", "fix"]:
            return f"must be an alignable name (string), got {_got(x)}"
        return f"{key} must be a string, got {_got(x)} (quote it)"
    if t == "string_too_short":
        return f"{key} must not be empty"
    if t in ("model_type", "model_attributes_type", "dict_type"):
        if leaf == "bounds":
            return f"bounds must be a mapping {_BOUNDS_HINT}, got {_got(x)}"
        return f"must be a mapping (key: value), got {_got(x)}"
    if t in ("list_type", "too_short", "too_long"):
        if names == ["modules"] and len(loc) == 1:
            if t == "list_type":
                return f"must be a list of modules, got {_typename(x)}"
            return "the list is empty; a geometry needs at least one module"
        if names == ["alignables"] and len(loc) == 1:
            if t == "list_type":
                return f"must be a list, got {_typename(x)}"
            return "the list is empty (omit the key for the default: every module its own alignable)"
        if names == ["scatterers"] and len(loc) == 1:
            return f"must be a list, got {_typename(x)}"
        if names[:2] == ["constraints", "fix"]:
            return f"must be a list of alignable names, got {_got(x)}"
        if leaf == "modules":  # an alignable's
            return f"{key} must be a non-empty list of module ids, got {_got(x)}"
        if leaf == "dofs":
            return f"{key} must be a list of dof names ({', '.join(DOFS)}), got {_short(x)}"
        if leaf == "resolution":
            return f"{key} must be a list of numbers, got {_got(x)}"
        return _lengths(loc, key, leaf, x)
    return f"{key}: {err.get('msg', t)}, got {_got(x)}"


def entry_label(doc, kind: str, i: int) -> str:
    """'modules[3] (id 7)', 'alignables[1] (name 'x')' or 'scatterers[0]', from the raw document."""
    where = f"{kind}[{i}]"
    e = _get(doc, (kind, i))
    if not isinstance(e, dict):
        return where
    if kind == "modules":
        mid = e.get("id")
        if type(mid) is int and INT32_MIN <= mid <= INT32_MAX:
            return f"{where} (id {mid})"
    elif kind == "alignables":
        name = e.get("name")
        if isinstance(name, str) and name:
            return f"{where} (name {name!r})"
    return where


def geometry_message(src: str, e, doc) -> str:
    """The first error of a GeometrySchema validation, as the reader's one line."""
    err = e.errors(include_url=False)[0]
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    if err["input"] is None and loc and isinstance(loc[-1], str):
        err = {**err, "type": "missing"}  # `key: null` reads as an absent key, as it always has
    if loc and loc[0] in ("modules", "scatterers", "alignables") and len(loc) >= 2:
        where = entry_label(doc, loc[0], loc[1])
        rest = loc[2:]
        if loc[0] == "modules" and rest[:1] == ("resolution",) and not isinstance(_get(doc, loc[:3]), (list, tuple)):
            rest = ("resolution",)  # a scalar resolution
        key = _key(rest)
    elif loc and loc[0] == "field":
        where, key = "field", _key(loc[1:])
    elif loc and loc[0] == "constraints":
        where, key = _key(loc), ""
    else:
        where, key = (_key(loc), "") if err["type"] not in ("string_type", "missing") else ("", _key(loc))
    if err["type"] == "missing" and len(loc) == 1:
        where = ""  # a top-level key
    msg = _geometry_phrase(err, loc, key, doc)
    return f"{src}: {where}: {msg}" if where else f"{src}: {msg}"


def constants_message(src: str, e, doc) -> str:
    """The first error of a ConstantsSchema validation, as the reader's one line."""
    err = e.errors(include_url=False)[0]
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    t, x, ctx = err["type"], err["input"], err.get("ctx") or {}
    path = _key(loc)
    if x is None and loc and isinstance(loc[-1], str) and t != "extra_forbidden":
        t = "missing"  # `key: null` reads as an absent key, as it always has
    if t == "missing":
        parent, leaf = _key(loc[:-1]), loc[-1]
        if leaf == "format":
            return f"{src}: missing required key 'format' (expected {CONSTANTS_FORMAT!r})"
        return f"{src}: {parent}: missing required key {leaf!r}" if parent else f"{src}: missing required key {leaf!r}"
    if t == "literal_error" and loc == ("format",):
        return f"{src}: format: unsupported format {_short(x)} (expected {CONSTANTS_FORMAT!r})"
    if t == "extra_forbidden":  # a key of delta / error that is not a dof
        return f"{src}: {_key(loc[:-1])}: unknown dof {_short(loc[-1])}; valid: {', '.join(DOFS)}"
    if t in ("float_type", "float_parsing"):
        return f"{src}: {path}: must be a number{_fits(x)}, got {_got(x)}"
    if t == "finite_number":
        return f"{src}: {path}: must be finite, got {_num(x)}"
    if t == "greater_than_equal":
        return f"{src}: {path}: an error must be >= {ctx.get('ge'):g}, got {_num(x)}"
    if t in ("model_type", "model_attributes_type", "dict_type"):
        if loc == ("alignables",):
            return f"{src}: alignables: must be a mapping name -> {{delta, error}}, got {_typename(x)}"
        if len(loc) == 2 and loc[0] == "alignables":
            return f"{src}: {path}: must be a mapping with 'delta' (and optionally 'error'), got {_typename(x)}"
        if loc == ("geometry",):
            return f"{src}: geometry: must be a mapping {{name, digest}}, got {_got(x)}"
        return f"{src}: {path}: must be a mapping dof -> value ({', '.join(DOFS)}), got {_got(x)}"
    if t in ("string_type", "string_pattern_mismatch"):
        if loc == ("geometry", "digest"):
            return f"{src}: geometry.digest: must be 'sha256:' and 64 hex digits, got {_short(x)}"
        if loc[:1] == ("parameters",):
            return f"{src}: {path}: must be a string 'alignable.dof', got {_short(x)}"
        return f"{src}: {path}: must be a string, got {_got(x)}"
    if t == "list_type":
        if loc == ("parameters",):
            return f"{src}: parameters: must be a list of 'alignable.dof' names, got {_typename(x)}"
        if loc == ("covariance",):
            return f"{src}: covariance: must be a matrix (a list of rows, one per parameter), got {_typename(x)}"
        return f"{src}: {path}: must be a row of numbers (one per parameter), got {_typename(x)}"
    return f"{src}: {path}: {err.get('msg', t)}, got {_got(x)}"
