"""A conditions database for alignment constants: tags, intervals of validity (IOVs),
provenance and the update decision of real-time alignment (docs/conditions.md).

The store lives in any database SQLAlchemy 2 reaches; a plain path means SQLite
(``conditions.sqlite`` -> ``sqlite:///conditions.sqlite``). Tables (schema
version ``SCHEMA_VERSION``, checked when a store is opened):

- ``kfalign_meta``: key/value, ``schema_version``; its row is the writers' lock.
- ``kfalign_geometry``: name, digest of the nominal geometry (kfalign.digests).
- ``kfalign_tag``: name, the geometry its payloads belong to.
- ``kfalign_payload``: one entry per alignment (or ``db put``): the run it was
  made for, the contract's constants JSON (validated on the way in and out),
  provenance (input files and digests, config, kfalign version, chi2/ndf,
  tracks, time), the update decision and its figures, deployed or not.
- ``kfalign_iov``: tag, payload, [first_run, last_run] (last_run NULL: open).

Rules: the IOVs of one tag never overlap; an open IOV may only start after the
first run of every IOV of the tag and closes the open one before it; a closed
IOV (``until``) may fill a gap. A payload whose geometry digest differs from
its tag's is refused. Every write is one transaction that first takes the
store's write lock (SQLite: ``BEGIN IMMEDIATE``; elsewhere ``SELECT ... FOR
UPDATE`` of the meta row; PostgreSQL also an advisory lock while creating the
schema), so concurrent writers in several processes are serialised and a
failed or killed write leaves nothing behind.
"""
from __future__ import annotations

import datetime as _dt
import fnmatch
import json
import math
import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .errors import InputError
from .geometry import DOFS

__all__ = ["SCHEMA_VERSION", "ConditionsStore", "open_store", "normalise_url", "UpdatePolicy", "decide",
           "constants_from_text", "constants_to_text"]

SCHEMA_VERSION = 1
_PG_LOCK_KEY = 0x6B66616C  # "kfal": the advisory lock held while a PostgreSQL schema is created


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def normalise_url(url) -> str:
    """A SQLAlchemy URL; a plain path (no '://') is an SQLite file."""
    s = os.fspath(url)
    if "://" in s:
        return s
    if not s:
        raise InputError("--db: empty database path")
    return "sqlite:///" + os.path.abspath(s)


def _display(url: str) -> str:
    """The URL without a password, for messages."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url


# --------------------------------------------------------------------------------------
# payloads: the contract's constants JSON
# --------------------------------------------------------------------------------------

def constants_to_text(c: dict) -> str:
    """Canonical JSON of checked constants (as read_constants returns them)."""
    doc = {"format": c["format"],
           "alignables": {n: ({"delta": e["delta"]} if e["error"] is None else {"delta": e["delta"], "error": e["error"]})
                          for n, e in c["alignables"].items()}}
    if c.get("parameters"):
        doc["parameters"] = list(c["parameters"])
    if c.get("covariance") is not None:
        doc["covariance"] = np.asarray(c["covariance"], dtype=np.float64).tolist()
    if c.get("geometry") is not None:
        doc["geometry"] = {k: v for k, v in c["geometry"].items() if v is not None}
    return json.dumps(doc, allow_nan=False, separators=(",", ":"))


def constants_from_text(text: str, src: str) -> dict:
    """Validate constants JSON (the contract) and return read_constants' dict."""
    from .io import _ConstantsChecker, _parse_json

    return _ConstantsChecker(src).check(_parse_json(src, text))


def _errors_of(c: dict) -> dict:
    """(alignable, dof) -> error of the free parameters (covariance diagonal, else the error block)."""
    out = {}
    params = c.get("parameters") or []
    cov = c.get("covariance")
    for k, p in enumerate(params):
        a, d = p.rsplit(".", 1)
        if cov is not None:
            out[(a, d)] = math.sqrt(max(float(cov[k, k]), 0.0))
        else:
            e = c["alignables"][a]["error"]
            out[(a, d)] = float(e[d]) if e is not None else 0.0
    if not params:
        for a, e in c["alignables"].items():
            for d in DOFS:
                if e["error"] is not None and e["error"][d] > 0:
                    out[(a, d)] = float(e["error"][d])
    return out


# --------------------------------------------------------------------------------------
# the update decision
# --------------------------------------------------------------------------------------

def _match(names, spec) -> list:
    pats = [spec] if isinstance(spec, str) else list(spec)
    out = []
    for n in names:
        if any(p in ("all", "*") or fnmatch.fnmatchcase(n, p) for p in pats):
            out.append(n)
    return out


@dataclass
class UpdatePolicy:
    """When a new set of constants is deployed (LHCb practice): the change from the
    constants in use is significant.

    max_chi2: deploy when chi2 = (new - old)^T C_new^-1 (new - old) over the new set's
    free parameters exceeds it (None: off). max_chi2_ndf: the same with chi2/ndf
    (ndf: the rank of C_new). dofs: named dofs, each entry {alignables: selection,
    dofs: [..] (default all), sigma: k, limit: value or {dof: value}}: deploy when
    any of them moves by more than k of its (new) error or by more than the limit
    (mm, rad). With no constants in use the set is always deployed.
    """

    max_chi2: Optional[float] = None
    max_chi2_ndf: Optional[float] = 10.0
    dofs: list = field(default_factory=list)

    KEYS = ("max_chi2", "max_chi2_ndf", "dofs")

    @classmethod
    def from_dict(cls, d, src: str = "update") -> "UpdatePolicy":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise InputError(f"{src}: must be a mapping with keys {', '.join(cls.KEYS)}")
        bad = sorted(set(d) - set(cls.KEYS))
        if bad:
            raise InputError(f"{src}: unknown key(s) {bad}; known: {list(cls.KEYS)}")
        p = cls()
        for k in ("max_chi2", "max_chi2_ndf"):
            if k in d:
                v = d[k]
                if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
                    raise InputError(f"{src}.{k}: must be a number > 0 or null, got {v!r}")
                setattr(p, k, None if v is None else float(v))
        rules = d.get("dofs") or []
        if not isinstance(rules, list):
            raise InputError(f"{src}.dofs: must be a list of {{alignables, dofs, sigma, limit}}")
        p.dofs = []
        for i, r in enumerate(rules):
            w = f"{src}.dofs[{i}]"
            if not isinstance(r, dict):
                raise InputError(f"{w}: must be a mapping {{alignables, dofs, sigma, limit}}")
            bad = sorted(set(r) - {"alignables", "dofs", "sigma", "limit"})
            if bad:
                raise InputError(f"{w}: unknown key(s) {bad}; known: alignables, dofs, sigma, limit")
            sel = r.get("alignables", "all")
            if not isinstance(sel, (str, list)) or (isinstance(sel, list) and not all(isinstance(s, str) for s in sel)):
                raise InputError(f"{w}.alignables: a name, a glob pattern or a list of them, got {sel!r}")
            dofs = r.get("dofs", list(DOFS))
            dofs = [s.strip() for s in dofs.split(",")] if isinstance(dofs, str) else dofs
            if not isinstance(dofs, list) or any(x not in DOFS for x in dofs):
                raise InputError(f"{w}.dofs: must be a list of {', '.join(DOFS)}, got {dofs!r}")
            sigma = r.get("sigma")
            if sigma is not None and (isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not sigma > 0):
                raise InputError(f"{w}.sigma: must be a number > 0, got {sigma!r}")
            limit = r.get("limit")
            if isinstance(limit, dict):
                badd = [k for k in limit if k not in DOFS]
                if badd:
                    raise InputError(f"{w}.limit: unknown dof(s) {badd}")
                lim = {k: float(v) for k, v in limit.items()}
            elif limit is None:
                lim = None
            elif isinstance(limit, (int, float)) and not isinstance(limit, bool):
                lim = {k: float(limit) for k in dofs}
            else:
                raise InputError(f"{w}.limit: a number (mm or rad) or {{dof: number}}, got {limit!r}")
            if lim is not None and any(not v > 0 for v in lim.values()):
                raise InputError(f"{w}.limit: limits must be > 0")
            if sigma is None and lim is None:
                raise InputError(f"{w}: needs sigma and/or limit")
            p.dofs.append({"alignables": sel, "dofs": list(dofs),
                           "sigma": None if sigma is None else float(sigma), "limit": lim})
        return p

    @classmethod
    def from_config(cls, path) -> "UpdatePolicy":
        """The ``update:`` section of an align config file (default policy without one)."""
        if path is None:
            return cls()
        from .io import _load_document

        doc = _load_document(path)
        if doc is not None and not isinstance(doc, dict):
            raise InputError(f"{path}: the top level must be a mapping")
        return cls.from_dict((doc or {}).get("update"), f"{path}: update")

    def to_dict(self) -> dict:
        return {"max_chi2": self.max_chi2, "max_chi2_ndf": self.max_chi2_ndf, "dofs": self.dofs}


def change_chi2(old: Optional[dict], new: dict):
    """(chi2, ndf, changes): changes is [(alignable, dof, new - old, new error)] over
    the new set's free parameters; chi2 of the change with the new covariance (its
    pseudo-inverse in the correlation scale, eigenvalues below 1e-10 dropped; the
    diagonal errors when the set has no covariance); ndf its rank."""
    errs = _errors_of(new)
    params = [tuple(p.rsplit(".", 1)) for p in (new.get("parameters") or [])] or list(errs)
    changes = []
    for a, d in params:
        nv = new["alignables"][a]["delta"][d]
        ov = old["alignables"][a]["delta"][d] if old is not None and a in old["alignables"] else 0.0
        changes.append((a, d, nv - ov, errs.get((a, d), 0.0)))
    diff = np.array([c[2] for c in changes])
    err = np.array([c[3] for c in changes])
    ok = err > 0
    if not ok.any():
        return 0.0, 0, changes
    cov = new.get("covariance")
    if cov is not None and new.get("parameters"):
        C = np.asarray(cov, dtype=np.float64)[np.ix_(ok, ok)]
        s = 1.0 / err[ok]
        corr = C * s[:, None] * s[None, :]
        w, V = np.linalg.eigh(0.5 * (corr + corr.T))
        keep = w > 1e-10 * max(float(w.max()), 1e-300)
        x = V[:, keep].T @ (diff[ok] * s)
        chi2 = float(np.sum(x**2 / w[keep]))
        ndf = int(keep.sum())
    else:
        chi2 = float(np.sum((diff[ok] / err[ok]) ** 2))
        ndf = int(ok.sum())
    return chi2, ndf, changes


def decide(old: Optional[dict], new: dict, policy: Optional[UpdatePolicy] = None) -> dict:
    """The update decision: {"deploy", "reasons", "chi2", "ndf", "chi2_ndf", "max_pull",
    "named": [...], "policy"}. old: the constants in use (None: none, always deploy)."""
    policy = policy or UpdatePolicy()
    chi2, ndf, changes = change_chi2(old, new)
    reasons = []
    if old is None:
        reasons.append("no constants in use")
    chi2_ndf = chi2 / ndf if ndf else 0.0
    if policy.max_chi2 is not None and chi2 > policy.max_chi2:
        reasons.append(f"chi2 {chi2:.4g} > {policy.max_chi2:.4g}")
    if policy.max_chi2_ndf is not None and ndf and chi2_ndf > policy.max_chi2_ndf:
        reasons.append(f"chi2/ndf {chi2_ndf:.4g} > {policy.max_chi2_ndf:.4g} (ndf {ndf})")
    pulls = [(f"{a}.{d}", dv / e) for a, d, dv, e in changes if e > 0]
    imax = int(np.argmax([abs(p) for _, p in pulls])) if pulls else None
    named, warnings = [], []
    names = list(dict.fromkeys(a for a, _, _, _ in changes))
    by = {(a, d): (dv, e) for a, d, dv, e in changes}
    for k, rule in enumerate(policy.dofs):
        if not any((a, d) in by for a in _match(names, rule["alignables"]) for d in rule["dofs"]):
            warnings.append(f"update.dofs[{k}] ({rule['alignables']}: {', '.join(rule['dofs'])}) names no free "
                            "parameter of the new constants")
        for a in _match(names, rule["alignables"]):
            for d in rule["dofs"]:
                if (a, d) not in by:
                    continue
                dv, e = by[(a, d)]
                rec = {"parameter": f"{a}.{d}", "change": dv, "error": e,
                       "pull": dv / e if e > 0 else None, "rule": k, "exceeds": []}
                if rule["sigma"] is not None and e > 0 and abs(dv) > rule["sigma"] * e:
                    rec["exceeds"].append(f"|change| {abs(dv) / e:.3g} sigma > {rule['sigma']:g} sigma")
                lim = (rule["limit"] or {}).get(d)
                if lim is not None and abs(dv) > lim:
                    rec["exceeds"].append(f"|change| {abs(dv):.4g} > limit {lim:.4g}")
                for x in rec["exceeds"]:
                    reasons.append(f"{a}.{d}: {x}")
                named.append(rec)
    return {"deploy": bool(reasons), "reasons": reasons, "chi2": chi2, "ndf": ndf, "chi2_ndf": chi2_ndf,
            "max_pull": None if imax is None else {"parameter": pulls[imax][0], "pull": pulls[imax][1]},
            "named": named, "warnings": warnings, "policy": policy.to_dict()}


# --------------------------------------------------------------------------------------
# the store
# --------------------------------------------------------------------------------------

def _tables():
    from sqlalchemy import (BigInteger, Boolean, Column, Float, ForeignKey, Integer, MetaData, String, Table, Text,
                            UniqueConstraint)

    md = MetaData()
    meta = Table("kfalign_meta", md, Column("key", String(64), primary_key=True), Column("value", Text, nullable=False))
    geometry = Table("kfalign_geometry", md,
                     Column("id", Integer, primary_key=True, autoincrement=True),
                     Column("name", String(200), nullable=False),
                     Column("digest", String(80), nullable=False, unique=True),
                     Column("created_at", String(40), nullable=False))
    tag = Table("kfalign_tag", md,
                Column("id", Integer, primary_key=True, autoincrement=True),
                Column("name", String(200), nullable=False, unique=True),
                Column("geometry_id", Integer, ForeignKey("kfalign_geometry.id"), nullable=False),
                Column("created_at", String(40), nullable=False))
    payload = Table("kfalign_payload", md,
                    Column("id", Integer, primary_key=True, autoincrement=True),
                    Column("tag_id", Integer, ForeignKey("kfalign_tag.id"), nullable=False, index=True),
                    Column("run", BigInteger, nullable=False),
                    Column("constants", Text, nullable=False),
                    Column("constants_digest", String(80), nullable=False),
                    Column("inputs", Text, nullable=False),  # JSON list of {role, path, bytes, digest}
                    Column("config", Text, nullable=True),  # JSON
                    Column("kfalign_version", String(40), nullable=False),
                    Column("chi2", Float, nullable=True),
                    Column("ndf", BigInteger, nullable=True),
                    Column("tracks", BigInteger, nullable=True),
                    Column("seconds", Float, nullable=True),
                    Column("decision", Text, nullable=True),  # JSON
                    Column("deployed", Boolean, nullable=False),
                    Column("created_at", String(40), nullable=False))
    iov = Table("kfalign_iov", md,
                Column("id", Integer, primary_key=True, autoincrement=True),
                Column("tag_id", Integer, ForeignKey("kfalign_tag.id"), nullable=False),
                Column("payload_id", Integer, ForeignKey("kfalign_payload.id"), nullable=False, unique=True),
                Column("first_run", BigInteger, nullable=False),
                Column("last_run", BigInteger, nullable=True),
                Column("created_at", String(40), nullable=False),
                UniqueConstraint("tag_id", "first_run", name="kfalign_iov_tag_first"))
    return md, meta, geometry, tag, payload, iov


#: migrations from schema version v to v + 1: v -> callable(connection); none yet
MIGRATIONS: dict = {}


@dataclass
class Entry:
    """One stored payload with its IOV (None if it was not deployed)."""

    id: int
    tag: str
    run: int
    constants: dict
    deployed: bool
    iov: Optional[tuple]  # (first_run, last_run or None)
    decision: Optional[dict]
    provenance: dict


def _run_number(x, what="run") -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise InputError(f"{what}: must be an integer run number, got {x!r}")
    if x < 0:
        raise InputError(f"{what}: must be >= 0, got {x}")
    return int(x)


def _fmt_iov(first, last) -> str:
    return f"[{first}, open)" if last is None else f"[{first}, {last}]"


class ConditionsStore:
    """The conditions store at ``url`` (SQLAlchemy URL or SQLite path); created if missing
    (``create=True``), its schema version checked otherwise."""

    def __init__(self, url, create: bool = True):
        try:
            import sqlalchemy as sa
        except ImportError:  # pragma: no cover
            raise InputError("the conditions store needs SQLAlchemy 2: pip install 'SQLAlchemy>=2'") from None
        self.sa = sa
        self.url = normalise_url(url)
        self.label = os.fspath(url) if "://" not in os.fspath(url) else _display(self.url)
        self.md, self.t_meta, self.t_geometry, self.t_tag, self.t_payload, self.t_iov = _tables()
        try:
            u = sa.engine.make_url(self.url)
        except Exception as e:
            raise InputError(f"--db {url}: not a database URL or path: {e}") from None
        self.dialect = u.get_backend_name()
        if self.dialect == "sqlite":
            db = u.database or ""
            if db and db != ":memory:":
                d = os.path.dirname(os.path.abspath(db))
                if not os.path.isdir(d):
                    raise InputError(f"{db}: the folder {d} does not exist")
                if not create and not os.path.exists(db):
                    raise InputError(f"{db}: no conditions store here (file not found)")
            self.engine = sa.create_engine(self.url, connect_args={"timeout": 60})
            self._sqlite_events()
        else:
            try:
                self.engine = sa.create_engine(self.url, pool_pre_ping=True)
            except Exception as e:  # unknown dialect, missing driver
                raise InputError(f"--db {self.label}: cannot use this database: {e}") from None
        self._open(create)

    # -- connections -------------------------------------------------------------------
    def _sqlite_events(self):
        from sqlalchemy import event

        @event.listens_for(self.engine, "connect")
        def _connect(dbapi_conn, _rec):
            dbapi_conn.isolation_level = None  # transactions are begun below, not by pysqlite
            dbapi_conn.execute("PRAGMA foreign_keys = ON")

        @event.listens_for(self.engine, "begin")
        def _begin(conn):
            mode = conn.get_execution_options().get("kfalign_write")
            conn.exec_driver_sql("BEGIN IMMEDIATE" if mode else "BEGIN")

    def _db_error(self, e) -> InputError:
        return InputError(f"{self.label}: database error: {str(e).splitlines()[0]}")

    def _write(self, fn):
        """Run fn(conn) in one write transaction holding the store's lock."""
        sa = self.sa
        try:
            with self.engine.connect().execution_options(kfalign_write=True) as conn:
                with conn.begin():
                    conn.execute(sa.select(self.t_meta.c.value).where(self.t_meta.c.key == "schema_version")
                                 .with_for_update())
                    return fn(conn)
        except InputError:
            raise
        except sa.exc.SQLAlchemyError as e:
            raise self._db_error(e) from None

    def _read(self, fn):
        sa = self.sa
        try:
            with self.engine.connect() as conn:
                with conn.begin():
                    return fn(conn)
        except InputError:
            raise
        except sa.exc.SQLAlchemyError as e:
            raise self._db_error(e) from None

    def _open(self, create: bool):
        sa = self.sa

        def init(conn):
            if self.dialect == "postgresql":
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
            insp = sa.inspect(conn)
            if not insp.has_table("kfalign_meta"):
                others = [t for t in ("kfalign_geometry", "kfalign_tag", "kfalign_payload", "kfalign_iov")
                          if insp.has_table(t)]
                if others:
                    raise InputError(f"{self.label}: has kfalign tables ({', '.join(others)}) but no kfalign_meta: "
                                     "not a complete conditions store")
                if not create:
                    raise InputError(f"{self.label}: not a kfalign conditions store (no kfalign_meta table)")
                self.md.create_all(conn)
                conn.execute(self.t_meta.insert(), [{"key": "schema_version", "value": str(SCHEMA_VERSION)},
                                                    {"key": "created_at", "value": _now()}])
                return
            row = conn.execute(sa.select(self.t_meta.c.value)
                               .where(self.t_meta.c.key == "schema_version")).first()
            if row is None:
                raise InputError(f"{self.label}: kfalign_meta has no schema_version: not a conditions store")
            try:
                v = int(row[0])
            except ValueError:
                raise InputError(f"{self.label}: bad schema_version {row[0]!r}") from None
            if v > SCHEMA_VERSION:
                raise InputError(f"{self.label}: schema version {v} is newer than this kfalign's "
                                 f"({SCHEMA_VERSION}); upgrade kfalign")
            while v < SCHEMA_VERSION:
                if v not in MIGRATIONS:
                    raise InputError(f"{self.label}: schema version {v} has no migration to {v + 1}")
                MIGRATIONS[v](conn)
                v += 1
                conn.execute(self.t_meta.update().where(self.t_meta.c.key == "schema_version")
                             .values(value=str(v)))

        try:  # opening a store that must exist reads only (a read-only SQLite file opens)
            with self.engine.connect().execution_options(kfalign_write=create) as conn:
                with conn.begin():
                    init(conn)
        except InputError:
            self.engine.dispose()
            raise
        except sa.exc.SQLAlchemyError as e:
            self.engine.dispose()
            raise self._db_error(e) from None

    def close(self):
        self.engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- lookups -----------------------------------------------------------------------
    def _tag_row(self, conn, tag: str, required=True):
        sa = self.sa
        t, g = self.t_tag, self.t_geometry
        row = conn.execute(sa.select(t.c.id, t.c.name, g.c.name.label("geometry"), g.c.digest)
                           .join(g, g.c.id == t.c.geometry_id).where(t.c.name == tag)).first()
        if row is None and required:
            known = [r[0] for r in conn.execute(sa.select(t.c.name).order_by(t.c.name))]
            raise InputError(f"{self.label}: no tag {tag!r}" + (f"; tags: {', '.join(known)}" if known else
                                                                 " (the store is empty)"))
        return row

    def _iovs(self, conn, tag_id):
        sa = self.sa
        i = self.t_iov
        return conn.execute(sa.select(i.c.id, i.c.first_run, i.c.last_run, i.c.payload_id)
                            .where(i.c.tag_id == tag_id).order_by(i.c.first_run)).all()

    def _entry(self, row, tag, iov=None) -> Entry:
        src = f"{self.label}: tag {tag} payload {row.id}"
        c = constants_from_text(row.constants, src)
        prov = {"inputs": json.loads(row.inputs), "config": json.loads(row.config) if row.config else None,
                "kfalign_version": row.kfalign_version, "chi2": row.chi2, "ndf": row.ndf, "tracks": row.tracks,
                "seconds": row.seconds, "created_at": row.created_at}
        return Entry(id=int(row.id), tag=tag, run=int(row.run), constants=c, deployed=bool(row.deployed),
                     iov=iov, decision=json.loads(row.decision) if row.decision else None, provenance=prov)

    def find(self, tag: str, run: int) -> Optional[Entry]:
        """The entry whose IOV of ``tag`` covers ``run`` (None if none; InputError if no such tag)."""
        run = _run_number(run)
        sa = self.sa

        def q(conn):
            t = self._tag_row(conn, tag)
            i, p = self.t_iov, self.t_payload
            row = conn.execute(sa.select(p, i.c.first_run, i.c.last_run).join(i, i.c.payload_id == p.c.id)
                               .where(i.c.tag_id == t.id, i.c.first_run <= run,
                                      sa.or_(i.c.last_run.is_(None), i.c.last_run >= run))).first()
            if row is None:
                return None
            return self._entry(row, tag, (int(row.first_run), None if row.last_run is None else int(row.last_run)))

        return self._read(q)

    def get(self, tag: str, run: int) -> Entry:
        """Like find, but InputError when no IOV covers the run."""
        e = self.find(tag, run)
        if e is None:
            ivs = self.iovs(tag)
            have = ", ".join(_fmt_iov(a, b) for a, b, _ in ivs) or "none"
            raise InputError(f"{self.label}: tag {tag!r} has no IOV covering run {run} (IOVs: {have})")
        return e

    def has_tag(self, tag: str) -> bool:
        return self._read(lambda conn: self._tag_row(conn, tag, required=False) is not None)

    def tag_geometry(self, tag: str) -> Optional[dict]:
        row = self._read(lambda conn: self._tag_row(conn, tag, required=False))
        return None if row is None else {"name": row.geometry, "digest": row.digest}

    def iovs(self, tag: str) -> list:
        """[(first_run, last_run or None, payload id)] of ``tag`` in run order."""
        def q(conn):
            t = self._tag_row(conn, tag)
            return [(int(r.first_run), None if r.last_run is None else int(r.last_run), int(r.payload_id))
                    for r in self._iovs(conn, t.id)]

        return self._read(q)

    def entries(self, tag: str) -> list:
        """Every entry of ``tag`` (deployed or not), by run then insertion order."""
        sa = self.sa

        def q(conn):
            t = self._tag_row(conn, tag)
            i, p = self.t_iov, self.t_payload
            rows = conn.execute(sa.select(p, i.c.first_run, i.c.last_run)
                                .join(i, i.c.payload_id == p.c.id, isouter=True)
                                .where(p.c.tag_id == t.id).order_by(p.c.run, p.c.id)).all()
            return [self._entry(r, tag, None if r.first_run is None else
                                (int(r.first_run), None if r.last_run is None else int(r.last_run))) for r in rows]

        return self._read(q)

    def tags(self) -> list:
        """[{tag, geometry, digest, iovs, entries, first_run, open_since}] sorted by tag."""
        sa = self.sa

        def q(conn):
            out = []
            t, g = self.t_tag, self.t_geometry
            for r in conn.execute(sa.select(t.c.id, t.c.name, g.c.name.label("geometry"), g.c.digest)
                                  .join(g, g.c.id == t.c.geometry_id).order_by(t.c.name)):
                ivs = self._iovs(conn, r.id)
                n = conn.execute(sa.select(sa.func.count()).select_from(self.t_payload)
                                 .where(self.t_payload.c.tag_id == r.id)).scalar_one()
                out.append({"tag": r.name, "geometry": r.geometry, "digest": r.digest, "iovs":
                            [(int(x.first_run), None if x.last_run is None else int(x.last_run)) for x in ivs],
                            "entries": int(n)})
            return out

        return self._read(q)

    # -- writing -----------------------------------------------------------------------
    @staticmethod
    def _placement(iovs, since: int, until: Optional[int], tag: str):
        """The IOV to close (its id) for a new [since, until]; InputError on an overlap."""
        if until is not None and until < since:
            raise InputError(f"--until {until} is before --since {since}")
        to_close = None
        for r in iovs:
            a, b = int(r.first_run), (None if r.last_run is None else int(r.last_run))
            if a == since:
                raise InputError(f"tag {tag!r} already has an IOV starting at run {since}: {_fmt_iov(a, b)}")
            if until is None:
                if a > since:
                    raise InputError(f"an open IOV from run {since} would overlap {_fmt_iov(a, b)} of tag {tag!r}: "
                                     "open IOVs are appended after the last one (give --until to fill a gap)")
                if b is None:
                    to_close = r.id
                elif b >= since:
                    raise InputError(f"an IOV from run {since} would overlap {_fmt_iov(a, b)} of tag {tag!r}")
            else:
                hi_b = math.inf if b is None else b
                if a <= until and since <= hi_b:
                    raise InputError(f"IOV [{since}, {until}] would overlap {_fmt_iov(a, b)} of tag {tag!r}")
        return to_close

    def check_open(self, tag: str, since: int) -> None:
        """InputError now if an open IOV from ``since`` could not be added to ``tag``."""
        since = _run_number(since, "--run")

        def q(conn):
            t = self._tag_row(conn, tag, required=False)
            if t is not None:
                self._placement(self._iovs(conn, t.id), since, None, tag)

        self._read(q)

    def put(self, tag: str, run: int, constants: dict, deploy: bool = True, until: Optional[int] = None,
            geometry: Optional[dict] = None, provenance: Optional[dict] = None, decision: Optional[dict] = None,
            src: str = "constants", _after_payload=None) -> Entry:
        """Store ``constants`` (read_constants' dict) for ``tag`` made for ``run``; with ``deploy``
        as the IOV [run, until] (until None: open, closing the open IOV before it).

        geometry: {name, digest} of the nominal geometry (default: the constants' own
        ``geometry`` key; one of the two is needed, and they must agree). The tag is
        created with the first payload; later payloads must have its digest.
        provenance: {inputs, config, kfalign_version, chi2, ndf, tracks, seconds}.
        One transaction: all or nothing.
        """
        import kfalign

        sa = self.sa
        run = _run_number(run, "--since" if decision is None else "--run")
        if until is not None:
            until = _run_number(until, "--until")
            if not deploy:
                raise InputError("--until applies to a deployed entry only")
        text = constants_to_text(constants)
        checked = constants_from_text(text, src)  # what is stored reads back
        own = checked.get("geometry")
        if geometry is not None and own is not None and geometry["digest"] != own["digest"]:
            raise InputError(f"{src}: records geometry digest {own['digest']}, but the geometry given has "
                             f"{geometry['digest']}: the constants belong to another geometry")
        geo = geometry or own
        if geo is None:
            raise InputError(f"{src}: has no geometry digest (key 'geometry'); give the nominal geometry "
                             "(--geometry) it belongs to")
        if own is None:  # the payload records its geometry
            checked["geometry"] = {"name": geo.get("name"), "digest": geo["digest"]}
            text = constants_to_text(checked)
        import hashlib

        cdigest = "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()
        prov = dict(provenance or {})
        now = _now()

        def w(conn):
            g, t, p, i = self.t_geometry, self.t_tag, self.t_payload, self.t_iov
            trow = self._tag_row(conn, tag, required=False)
            if trow is None:
                grow = conn.execute(sa.select(g.c.id).where(g.c.digest == geo["digest"])).first()
                gid = grow.id if grow is not None else conn.execute(
                    g.insert().values(name=str(geo.get("name") or "unnamed"), digest=geo["digest"], created_at=now)
                ).inserted_primary_key[0]
                tid = conn.execute(t.insert().values(name=tag, geometry_id=gid, created_at=now)).inserted_primary_key[0]
                iovs = []
            else:
                if trow.digest != geo["digest"]:
                    raise InputError(f"{src}: refused: made for geometry {geo.get('name') or '?'} ({geo['digest']}), "
                                     f"but tag {tag!r} holds constants of geometry {trow.geometry} ({trow.digest})")
                tid = trow.id
                iovs = self._iovs(conn, tid)
            to_close = self._placement(iovs, run, until, tag) if deploy else None
            pid = conn.execute(p.insert().values(
                tag_id=tid, run=run, constants=text, constants_digest=cdigest,
                inputs=json.dumps(prov.get("inputs") or []),
                config=None if prov.get("config") is None else json.dumps(prov["config"], default=str),
                kfalign_version=str(prov.get("kfalign_version") or kfalign.__version__),
                chi2=prov.get("chi2"), ndf=prov.get("ndf"), tracks=prov.get("tracks"), seconds=prov.get("seconds"),
                decision=None if decision is None else json.dumps(decision, default=float),
                deployed=bool(deploy), created_at=now)).inserted_primary_key[0]
            if _after_payload is not None:  # tests: a write that fails or is killed halfway
                _after_payload()
            if deploy:
                if to_close is not None:
                    conn.execute(i.update().where(i.c.id == to_close).values(last_run=run - 1))
                conn.execute(i.insert().values(tag_id=tid, payload_id=pid, first_run=run, last_run=until,
                                               created_at=now))
            return int(pid)

        pid = self._write(w)
        return Entry(id=pid, tag=tag, run=run, constants=checked, deployed=bool(deploy),
                     iov=(run, until) if deploy else None, decision=decision,
                     provenance={**prov, "created_at": now})


def open_store(url, create: bool = True) -> ConditionsStore:
    return ConditionsStore(url, create=create)
