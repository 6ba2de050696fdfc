"""The typed schema of the align config (pydantic v2).

Every key of the YAML config (docs/alignment.md) has a type and a range here;
``check_config(doc, src)`` validates a whole document before any work starts and
raises one :class:`InputError` naming the file and the key, e.g.::

    align.yaml: convergence.max_iterations must be an integer >= 1, got string 'three'

Numbers: integers must be integers (``3``, not ``3.5`` or ``"3"``); a float key
takes an integer or a float, and also a string that is a number (``"1e-3"``:
YAML 1.1, as PyYAML's safe_load reads it, makes ``1e-3`` a string; kfalign's own
loader reads it as the number). NaN and infinities are refused everywhere.
Booleans must be ``true`` or ``false``. A key that expects a list of names
(``constraints.fix``, an alignable spec) also takes one name.
"""
from __future__ import annotations

import math
import re
from typing import Annotated, Any, Literal, Optional, Union

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictInt,
    StrictStr,
    ValidationError,
)

from pydantic_core import PydanticCustomError

from .errors import InputError
from .geometry import DOFS

__all__ = ["check_config", "check_constraints", "ConfigSchema", "GRADIENTS", "TRACKS_FROM", "SPARSE_ERRORS", "SPARSE_METHODS"]

GRADIENTS = ("marginal", "profile", "fixed")
TRACKS_FROM = ("upstream", "beam_line")
# which errors the sparse solver computes (solver: errors:)
SPARSE_ERRORS = ("all", "selected", "none")
SPARSE_METHODS = ("ldlt", "direct", "minres")
#: the sparse LDL^T's fill-reducing orderings: AMD (faer) or nested dissection (METIS)
SPARSE_ORDERINGS = ("auto", "amd", "nested_dissection")
#: auto: nested dissection from this many free parameters on (35% fewer flops at 10^5 on a tracker; at 34k
#: as fast, and `kfalign align` with every error peaks at 1.98 GB against AMD's 2.11)
ND_FROM = 30_000
MODES = ("Tx", "Ty", "Tz", "Rx", "Ry", "Rz", "Szx", "Szy", "Szz")
_INT32_MAX = 2**31 - 1


def _number_from_text(x):
    """A string that is a number ('1e-3', as YAML 1.1 leaves it) -> float; others unchanged."""
    if isinstance(x, bool):  # true / false are not numbers
        raise PydanticCustomError("float_type", "Input should be a valid number")
    if isinstance(x, str):
        try:
            return float(x.strip())
        except ValueError:
            return x
    return x


def _plain_int(x):
    """numpy integers are integers (the API's callers pass them); nothing else is converted."""
    try:
        import numpy as np

        if isinstance(x, np.integer):
            return int(x)
    except ImportError:  # pragma: no cover
        pass
    return x


def _one_or_list(x):
    """One name where a list of names is expected -> a list of that name (not its letters)."""
    return [x] if isinstance(x, str) else x


def dof_list(x):
    if isinstance(x, str):
        return [s.strip() for s in x.split(",") if s.strip()]
    return x


def _true_is_empty(x):
    return {} if x is True else x


Int = Annotated[StrictInt, BeforeValidator(_plain_int)]
Num = Annotated[float, BeforeValidator(_number_from_text), Field(allow_inf_nan=False)]
PosNum = Annotated[float, BeforeValidator(_number_from_text), Field(gt=0, allow_inf_nan=False)]
NonNegNum = Annotated[float, BeforeValidator(_number_from_text), Field(ge=0, allow_inf_nan=False)]
Dof = Literal[DOFS]  # type: ignore[valid-type]
DofList = Annotated[list[Dof], BeforeValidator(dof_list)]
NameList = Annotated[list[StrictStr], BeforeValidator(_one_or_list)]
# an alignable selection: a name, a glob pattern ("mod0*"), "all", or a list of them
Selection = Annotated[list[StrictStr], BeforeValidator(_one_or_list)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False, validate_default=False)


class AlignableSchema(_Model):
    name: Annotated[StrictStr, Field(min_length=1)]
    modules: Annotated[list[Annotated[Int, Field(ge=-(2**31), le=_INT32_MAX)]], Field(min_length=1)]
    dofs: DofList = list(DOFS)
    frame: Literal["local", "global"] = "local"


class LagrangeSchema(_Model):
    alignables: Selection = ["all"]
    modes: Annotated[list[Literal[MODES]], BeforeValidator(dof_list)] = list(MODES)  # type: ignore[valid-type]
    value: Union[Num, dict[Literal[MODES], Num]] = 0.0  # type: ignore[valid-type]


class SurveySchema(_Model):
    alignables: Optional[Selection] = None
    alignable: Optional[Selection] = None
    dofs: Optional[DofList] = None
    dof: Optional[DofList] = None
    value: Union[Num, dict[Dof, Num]] = 0.0
    sigma: Union[PosNum, dict[Dof, PosNum]]


class ConstraintsSchema(_Model):
    fix: Optional[NameList] = None
    lagrange: Optional[list[LagrangeSchema]] = None
    survey: Optional[list[SurveySchema]] = None


class CutsSchema(_Model):
    track_chi2_ndf: Optional[PosNum] = None
    track_chi2_ndf_ceiling: PosNum = 1.0e4
    min_hits: Annotated[Int, Field(ge=0)] = 10


class ConvergenceSchema(_Model):
    max_iterations: Annotated[Int, Field(ge=1, le=100_000)] = 10
    delta_chi2_per_dof: NonNegNum = 4.0
    max_mode_chi2: NonNegNum = 1.0
    max_step_sigma: NonNegNum = 1.0
    accelerate: StrictBool = True


class SolverSchema(_Model):
    eigenvalue_cut: Optional[NonNegNum] = None
    precondition: StrictBool = True
    local: StrictBool = False
    sparse: Optional[StrictBool] = None
    method: Literal[SPARSE_METHODS] = "ldlt"  # type: ignore[valid-type]
    ordering: Literal[SPARSE_ORDERINGS] = "auto"  # type: ignore[valid-type]
    gradient: Literal[GRADIENTS] = "marginal"  # type: ignore[valid-type]
    tracks_from: Literal[TRACKS_FROM] = "upstream"  # type: ignore[valid-type]
    # which errors the sparse solver computes (None: the method's default, AlignConfig.sparse_errors)
    errors: Optional[Literal[SPARSE_ERRORS]] = None  # type: ignore[valid-type]
    error_alignables: Optional[Union[StrictStr, list[StrictStr]]] = None


class FitSchema(_Model):
    momentum: PosNum = 10.0
    mass: NonNegNum = 0.13957
    max_iterations: Annotated[Int, Field(ge=1, le=10_000)] = 10
    tol_chi2: PosNum = 1e-3
    seed_sigma: Optional[Annotated[list[PosNum], Field(min_length=3, max_length=3)]] = None
    material: StrictBool = True
    max_hits_per_track: Annotated[Int, Field(ge=1, le=100_000)] = 1000


class BeamSpotSchema(_Model):
    x: Num
    y: Num
    sigma_x: PosNum
    sigma_y: PosNum


class MassSchema(_Model):
    mother: PosNum
    daughters: Annotated[list[NonNegNum], Field(min_length=2, max_length=2)]


class VertexSchema(_Model):
    max_chi2_ndf: PosNum = 10.0
    min_tracks: Annotated[Int, Field(ge=2)] = 2
    max_tracks: Annotated[Int, Field(ge=2)] = 15
    beam_spot: Optional[BeamSpotSchema] = None
    mass: Optional[MassSchema] = None


class ConfigSchema(_Model):
    dofs: Optional[DofList] = None
    alignables: Optional[list[AlignableSchema]] = None
    constraints: Optional[ConstraintsSchema] = None
    cuts: Optional[CutsSchema] = None
    convergence: Optional[ConvergenceSchema] = None
    solver: Optional[SolverSchema] = None
    fit: Optional[FitSchema] = None
    vertex: Annotated[Optional[VertexSchema], BeforeValidator(_true_is_empty)] = None
    update: Any = None  # the update policy of `align --db`: checked by kfalign.conditions.UpdatePolicy


# ---------------------------------------------------------------------------------------------
# messages

_TYPE_WORDS = {dict: "mapping", list: "list", str: "string", bool: "boolean", type(None): "null",
               int: "integer", float: "number"}


def _got(x) -> str:
    s = repr(x)
    s = s if len(s) <= 60 else s[:57] + "..."
    return f"{_TYPE_WORDS.get(type(x), type(x).__name__)} {s}"


def _path(loc) -> str:
    out = ""
    for p in loc:
        if isinstance(p, int):
            out += f"[{p}]"
        elif "[" in p or p in ("float", "int", "str", "bool") or p.startswith("function-"):
            continue  # a union member's or a validator's tag, not a key
        else:
            out += ("." if out else "") + p
    return out


def _what(err: dict) -> str:
    t, ctx = err["type"], err.get("ctx") or {}
    if t == "extra_forbidden":
        return "unknown key"
    if t == "missing":
        return "is a required key"
    if t == "bool_type" or t == "bool_parsing":
        return "must be true or false"
    if t.startswith("int_") or t == "int_type":
        return "must be an integer"
    if t in ("float_type", "float_parsing"):
        return "must be a number"
    if t == "finite_number":
        return "must be finite"
    if t == "greater_than_equal":
        return f"must be a number >= {ctx.get('ge')}"
    if t == "greater_than":
        return f"must be a number > {ctx.get('gt')}"
    if t == "less_than_equal":
        return f"must be a number <= {ctx.get('le')}"
    if t == "literal_error":
        return f"must be one of {ctx.get('expected', '').replace(' or ', ', ')}".replace("'", "")
    if t in ("list_type", "tuple_type"):
        return "must be a list"
    if t in ("dict_type", "model_type", "model_attributes_type"):
        return "must be a mapping (key: value)"
    if t in ("string_type", "string_sub_type"):
        return "must be a string (quote it)"
    if t == "too_short":
        return f"must have at least {ctx.get('min_length')} entr{'y' if ctx.get('min_length') == 1 else 'ies'}"
    if t == "too_long":
        return f"must have at most {ctx.get('max_length')} entries"
    if t == "string_too_short":
        return "must not be empty"
    return err.get("msg", t)


# a key's expected type, said once for the union of a number and a mapping
_UNION_WORDS = {"value": "a number or a mapping {dof or mode: number}",
                "sigma": "a number > 0 or a mapping {dof: number > 0}"}


def _message(src: str, e: ValidationError, known: Optional[dict] = None) -> str:
    errs = e.errors(include_url=False)
    first = errs[0]
    key = _path(first["loc"])
    # a union (number | mapping) reports one error per member: say what it takes
    same = [x for x in errs if _path(x["loc"]).split(".")[-1:] == key.split(".")[-1:]]
    leaf = key.split(".")[-1].split("[")[0]
    if len({tuple(x["loc"]) for x in same}) > 1 and leaf in _UNION_WORDS and first["type"] != "extra_forbidden":
        what = f"must be {_UNION_WORDS[leaf]}"
    else:
        what = _what(first)
    if first["type"] == "extra_forbidden":
        parent = key.rsplit(".", 1)[0] if "." in key else ""
        return (f"{src}: unknown key {key.rsplit('.', 1)[-1]!r}" + (f" in {parent}" if parent else "")
                + (f"; known: {', '.join(known[parent])}" if known and parent in known else ""))
    if first["type"] == "missing":
        return f"{src}: {key}: missing required key"
    more = len({_path(x["loc"]) for x in errs}) - 1
    tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more > 0 else ""
    hint = next((h for pat, h in _HINTS if re.fullmatch(pat, key)), "")
    return f"{src}: {key} {what}, got {_got(first['input'])}{tail}{hint}"


# working examples, for the entries whose syntax is easy to get wrong
_HINTS = [(r"constraints\.lagrange\[\d+\]",
           "; e.g. constraints: {lagrange: [{alignables: all, modes: [Tx, Ty]}]}"),
          (r"constraints\.survey\[\d+\]",
           "; e.g. constraints: {survey: [{alignables: [mod00], dofs: [Tx, Ty], value: 0.0, sigma: 0.01}]}")]


def _known(model) -> dict:
    out = {"": list(model.model_fields)}
    for name, f in model.model_fields.items():
        ann = f.annotation
        for sub in (ann, *getattr(ann, "__args__", ())):
            if isinstance(sub, type) and issubclass(sub, BaseModel):
                out[name] = list(sub.model_fields)
    return out


_KNOWN = _known(ConfigSchema)


def check_config(doc, src: str = "config") -> ConfigSchema:
    """Validate a whole align config document; InputError naming ``src`` and the key."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise InputError(f"{src}: the top level must be a mapping, got {_got(doc)}")
    bad = [k for k in doc if not isinstance(k, str)]
    if bad:
        raise InputError(f"{src}: key {bad[0]!r} must be a string")
    unknown = [k for k in doc if k not in ConfigSchema.model_fields]
    if unknown:
        raise InputError(f"{src}: unknown key(s) {sorted(unknown)}; known: {list(ConfigSchema.model_fields)}")
    try:
        cfg = ConfigSchema.model_validate(doc)
    except ValidationError as e:
        raise InputError(_message(src, e, _KNOWN)) from None
    except (TypeError, ValueError, RecursionError) as e:  # e.g. unhashable mapping keys
        raise InputError(f"{src}: not a valid config ({type(e).__name__}: {e})") from None
    v = cfg.vertex
    if v is not None and v.max_tracks < v.min_tracks:
        raise InputError(f"{src}: vertex.max_tracks must be >= vertex.min_tracks, got {v.max_tracks} < {v.min_tracks}")
    if doc.get("update") is not None:
        from .conditions import UpdatePolicy

        UpdatePolicy.from_dict(doc["update"], f"{src}: update")
    return cfg


def check_constraints(cons, src: str) -> ConstraintsSchema:
    """The ``constraints`` mapping (of a geometry file or a config), validated."""
    if cons is None:
        cons = {}
    try:
        return ConstraintsSchema.model_validate(cons)
    except ValidationError as e:
        raise InputError(_message(src, e, {"": list(ConstraintsSchema.model_fields)})) from None
    except (TypeError, ValueError, RecursionError) as e:
        raise InputError(f"{src}: not a valid constraints mapping ({type(e).__name__}: {e})") from None

