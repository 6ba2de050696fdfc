"""The conditions store (kfalign.conditions): IOV rules, refused payloads, round trips,
concurrent writers (two processes), the update decision, and the `kfalign db` commands.

Store tests run on SQLite and on PostgreSQL; the PostgreSQL ones need
KFALIGN_TEST_PG_URL (set by .ci/run, which starts a server) and are skipped
without it, except under CI=true where its absence fails them.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid

import numpy as np
import pytest

from kfalign import conditions as C
from kfalign.cli import main
from kfalign.digests import file_digest, geometry_digest
from kfalign.errors import InputError
from kfalign.io import read_constants, write_constants

PY = os.path.join(os.path.dirname(__file__), "..", "python")
DIG_A = "sha256:" + "a" * 64
DIG_B = "sha256:" + "b" * 64


def _pg_url():
    url = os.environ.get("KFALIGN_TEST_PG_URL")
    if not url:
        if os.environ.get("CI") == "true":
            pytest.fail("CI=true but KFALIGN_TEST_PG_URL is unset: .ci/run must start PostgreSQL")
        pytest.skip("KFALIGN_TEST_PG_URL not set (no PostgreSQL server)")
    return url


@pytest.fixture
def pg_db():
    """A fresh PostgreSQL database (created and dropped around the test)."""
    import sqlalchemy as sa

    url = _pg_url()
    name = "kfalign_test_" + uuid.uuid4().hex[:12]
    admin = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    u = sa.engine.make_url(url).set(database=name)
    yield u.render_as_string(hide_password=False)
    with admin.connect() as c:
        c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return str(tmp_path / "conditions.sqlite")
    return request.getfixturevalue("pg_db")


def constants(tx=0.0, ty=0.0, err=0.001, digest=DIG_A, cov=None, names=("A", "B")):
    """Checked constants: alignables A, B with Tx, Ty free."""
    al, params = {}, []
    for k, n in enumerate(names):
        al[n] = {"delta": {"Tx": tx + 0.1 * k, "Ty": ty}, "error": {"Tx": err, "Ty": err}}
        params += [f"{n}.Tx", f"{n}.Ty"]
    doc = {"format": "alignment-constants/1", "alignables": al, "parameters": params,
           "covariance": (np.eye(len(params)) * err**2 if cov is None else cov).tolist()}
    if digest is not None:
        doc["geometry"] = {"name": "g", "digest": digest}
    return C.constants_from_text(json.dumps(doc), "test")


def no_overlap(iovs):
    """IOVs sorted by first run never overlap and only the last one is open."""
    for (a1, b1, _), (a2, b2, _) in zip(iovs, iovs[1:]):
        assert b1 is not None and b1 < a2, (iovs,)
    return True


# --------------------------------------------------------------------------------------
# IOV rules
# --------------------------------------------------------------------------------------

def test_iov_rules(url):
    s = C.open_store(url)
    s.put("T", 10, constants(0.01))
    assert s.iovs("T") == [(10, None, 1)]
    s.put("T", 20, constants(0.02))  # a new open IOV closes the previous one
    assert [(a, b) for a, b, _ in s.iovs("T")] == [(10, 19), (20, None)]
    assert s.get("T", 10).constants["alignables"]["A"]["delta"]["Tx"] == 0.01
    assert s.get("T", 19).constants["alignables"]["A"]["delta"]["Tx"] == 0.01
    assert s.get("T", 20).constants["alignables"]["A"]["delta"]["Tx"] == 0.02
    assert s.get("T", 10**9).iov == (20, None)
    with pytest.raises(InputError, match="no IOV covering run 5"):
        s.get("T", 5)
    # an open IOV inside the history, or at an existing start, is refused and leaves nothing
    with pytest.raises(InputError, match="would overlap"):
        s.put("T", 15, constants())
    with pytest.raises(InputError, match="already has an IOV starting at run 20"):
        s.put("T", 20, constants())
    # closed IOVs fill gaps, never overlap
    s.put("T", 1, constants(0.001), until=5)
    for since, until in ((5, 12), (4, 7), (9, 10), (30, 40), (0, 3)):
        with pytest.raises(InputError, match="overlap"):
            s.put("T", since, constants(), until=until)
    s.put("T", 6, constants(0.006), until=9)
    assert [(a, b) for a, b, _ in s.iovs("T")] == [(1, 5), (6, 9), (10, 19), (20, None)]
    assert s.get("T", 7).constants["alignables"]["A"]["delta"]["Tx"] == 0.006
    assert no_overlap(s.iovs("T"))
    assert len(s.entries("T")) == 4  # the refused puts left no payload
    with pytest.raises(InputError, match="before --since"):
        s.put("T", 50, constants(), until=49)
    # an entry that is not deployed has no IOV and changes none
    e = s.put("T", 25, constants(0.5), deploy=False, decision={"deploy": False})
    assert e.iov is None and s.get("T", 25).run == 20 and len(s.entries("T")) == 5
    # tags are independent
    s.put("U", 15, constants())
    assert s.iovs("U") == [(15, None, 6)] and s.get("T", 15).iov == (10, 19)
    assert [t["tag"] for t in s.tags()] == ["T", "U"]
    with pytest.raises(InputError, match="no tag 'V'; tags: T, U"):
        s.get("V", 1)
    s.close()


def test_refused_payloads(url, tmp_path):
    s = C.open_store(url)
    s.put("T", 1, constants(digest=DIG_A))
    with pytest.raises(InputError, match="refused: made for geometry .*bbbb.*tag 'T' holds constants of geometry g"):
        s.put("T", 2, constants(digest=DIG_B))
    with pytest.raises(InputError, match="has no geometry digest"):
        s.put("U", 2, constants(digest=None))
    # without its own digest the payload takes the one given and records it
    e = s.put("U", 2, constants(digest=None), geometry={"name": "g", "digest": DIG_A})
    assert s.get("U", 2).constants["geometry"]["digest"] == DIG_A and e.constants["geometry"]["digest"] == DIG_A
    with pytest.raises(InputError, match="belong to another geometry"):
        s.put("U", 3, constants(digest=DIG_A), geometry={"name": "h", "digest": DIG_B})
    # invalid constants never reach the store
    bad = constants()
    bad["covariance"] = -bad["covariance"]
    with pytest.raises(InputError, match="variance of A.Tx must be >= 0"):
        s.put("T", 5, bad)
    assert len(s.entries("T")) == 1 and len(s.entries("U")) == 1
    s.close()


def test_half_written_entry_leaves_nothing(url):
    s = C.open_store(url)
    s.put("T", 1, constants(0.01))

    def boom():
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        s.put("T", 5, constants(0.05), _after_payload=boom)
    assert s.iovs("T") == [(1, None, 1)] and len(s.entries("T")) == 1  # previous IOV still open, no payload
    s.put("T", 5, constants(0.05))
    assert [(a, b) for a, b, _ in s.iovs("T")] == [(1, 4), (5, None)]
    s.close()


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[1])
    from kfalign import conditions as C
    import json
    doc = json.loads(sys.argv[3])
    s = C.open_store(sys.argv[2])
    def hang():
        open(sys.argv[4], "w").close()
        time.sleep(120)
    s.put("T", 7, C.constants_from_text(json.dumps(doc), "x"), _after_payload=hang)
""")


def _doc(tx=0.0, digest=DIG_A):
    return {"format": "alignment-constants/1", "alignables": {"A": {"delta": {"Tx": tx}, "error": {"Tx": 0.001}}},
            "parameters": ["A.Tx"], "covariance": [[1e-6]], "geometry": {"name": "g", "digest": digest}}


def test_killed_writer_leaves_nothing(url, tmp_path):
    """A process killed (SIGKILL) in the middle of a put: the store has no trace of it and
    takes the next write."""
    s = C.open_store(url)
    s.put("T", 1, constants(0.01))
    flag = tmp_path / "in-transaction"
    p = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, PY, url, json.dumps(_doc(0.07)), str(flag)])
    try:
        t0 = time.time()
        while not flag.exists():
            assert p.poll() is None, "the writer exited before its transaction"
            assert time.time() - t0 < 60
            time.sleep(0.05)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
    s2 = C.open_store(url)
    assert s2.iovs("T") == [(1, None, 1)] and [e.run for e in s2.entries("T")] == [1]
    s2.put("T", 7, constants(0.07))
    assert [(a, b) for a, b, _ in s2.iovs("T")] == [(1, 6), (7, None)]
    s2.close()
    s.close()


_WRITER = textwrap.dedent("""
    import json, os, sys, time
    sys.path.insert(0, sys.argv[1])
    from kfalign import conditions as C
    from kfalign.errors import InputError
    url, who, sync, n = sys.argv[2], int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
    open(f"{sync}.ready{who}", "w").close()     # imported: wait for the other process
    t0 = time.time()
    while not os.path.exists(f"{sync}.go") and time.time() - t0 < 120:
        time.sleep(0.001)
    s = C.open_store(url)   # both processes may create the schema at once
    done = {"shared": [], "refused": [], "own": []}
    for k in range(n):
        run = 2 * k + who           # interleaved runs: one writer's put may come after a later run
        doc = {"format": "alignment-constants/1",
               "alignables": {"A": {"delta": {"Tx": run * 1e-3}, "error": {"Tx": 1e-4}}},
               "parameters": ["A.Tx"], "covariance": [[1e-8]],
               "geometry": {"name": "g", "digest": "sha256:" + "a" * 64}}
        c = C.constants_from_text(json.dumps(doc), "w")
        try:
            s.put("shared", run, c, provenance={"inputs": [{"role": "writer", "path": str(who)}]})
            done["shared"].append(run)
        except InputError as e:
            assert "overlap" in str(e) or "already has" in str(e), e
            done["refused"].append(run)
        s.put(f"own{who}", run, c)
        done["own"].append(run)
    print(json.dumps(done))
""")


def test_two_processes_write_at_once(url, tmp_path):
    """Two processes create the store and write to one tag (and one each) at the same time:
    no overlapping IOVs, no half entries, every successful put is there and nothing else."""
    n = 25
    sync = str(tmp_path / "sync")
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER, PY, url, str(who), sync, str(n)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for who in (0, 1)]
    t0 = time.time()
    while not all(os.path.exists(f"{sync}.ready{w}") for w in (0, 1)):
        assert all(p.poll() is None for p in procs) and time.time() - t0 < 120
        time.sleep(0.01)
    open(f"{sync}.go", "w").close()  # both start at once, the store not yet created
    results = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
        results.append(json.loads(out.strip().splitlines()[-1]))
    s = C.open_store(url, create=False)
    ok = sorted(results[0]["shared"] + results[1]["shared"])
    iovs = s.iovs("shared")
    assert no_overlap(iovs)
    assert [a for a, _, _ in iovs] == ok  # exactly the successful puts
    assert len(results[0]["refused"]) + len(results[1]["refused"]) + len(ok) == 2 * n
    entries = s.entries("shared")
    assert sorted(e.run for e in entries) == ok  # refused puts left no payload
    for e in entries:  # complete entries: payload, IOV, provenance
        assert e.deployed and e.iov[0] == e.run
        assert e.constants["alignables"]["A"]["delta"]["Tx"] == pytest.approx(e.run * 1e-3, abs=1e-15)
        assert e.provenance["inputs"][0]["role"] == "writer"
    for (a, b, pid), nxt in zip(iovs, [x[0] for x in iovs[1:]] + [None]):
        assert b == (None if nxt is None else nxt - 1)  # each closed exactly before the next
    for who in (0, 1):
        runs = [a for a, _, _ in s.iovs(f"own{who}")]
        assert runs == [2 * k + who for k in range(n)]
        assert no_overlap(s.iovs(f"own{who}"))
    s.close()


# --------------------------------------------------------------------------------------
# schema and round trips
# --------------------------------------------------------------------------------------

def test_schema_version_checked(tmp_path):
    import sqlalchemy as sa

    p = tmp_path / "c.sqlite"
    C.open_store(p).close()
    eng = sa.create_engine(f"sqlite:///{p}")
    with eng.begin() as c:
        c.execute(sa.text("UPDATE kfalign_meta SET value = '99' WHERE key = 'schema_version'"))
    with pytest.raises(InputError, match="schema version 99 is newer"):
        C.open_store(p)
    with eng.begin() as c:
        c.execute(sa.text("UPDATE kfalign_meta SET value = '0' WHERE key = 'schema_version'"))
    with pytest.raises(InputError, match="schema version 0 has no migration to 1"):
        C.open_store(p)
    other = tmp_path / "other.sqlite"
    with sa.create_engine(f"sqlite:///{other}").begin() as c:
        c.execute(sa.text("CREATE TABLE kfalign_iov (x int)"))
    with pytest.raises(InputError, match="no kfalign_meta"):
        C.open_store(other)
    with pytest.raises(InputError, match="no conditions store here"):
        C.open_store(tmp_path / "missing.sqlite", create=False)
    with pytest.raises(InputError, match="does not exist"):
        C.open_store(tmp_path / "no" / "such" / "dir.sqlite")


def test_round_trip_through_the_store_and_cli(url, tmp_path, capsys):
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4))
    cov = (A @ A.T) * 1e-8
    c = constants(0.0123456789012345, -0.004, cov=cov)
    f = tmp_path / "in.json"
    write_constants(f, {n: {"delta": v["delta"], "error": v["error"]} for n, v in c["alignables"].items()},
                    c["parameters"], c["covariance"], geometry=c["geometry"])
    assert main(["db", "put", "--db", url, "--tag", "T", "--since", "100", str(f)]) == 0
    assert "IOV [100, open)" in capsys.readouterr().out
    out = tmp_path / "out.json"
    assert main(["db", "get", "--db", url, "--tag", "T", "--run", "12345", "--out", str(out)]) == 0
    a, b = read_constants(f), read_constants(out)
    assert a["alignables"] == b["alignables"] and a["parameters"] == b["parameters"]
    assert np.array_equal(a["covariance"], b["covariance"]) and a["geometry"] == b["geometry"]
    assert out.read_text() == f.read_text()  # byte for byte the file that went in
    e = C.open_store(url).get("T", 100)
    assert e.provenance["inputs"][0]["digest"] == file_digest(f)
    assert e.provenance["kfalign_version"]
    # a second put closes the first; list shows both IOVs
    assert main(["db", "put", "--db", url, "--tag", "T", "--since", "200", str(f)]) == 0
    assert "closed the previous IOV to [100, 199]" in capsys.readouterr().out
    assert main(["db", "list", "--db", url]) == 0
    o = capsys.readouterr().out
    assert "tag T: geometry g" in o and "[100, 199]" in o and "[200, open)" in o
    # errors are messages, not tracebacks
    assert main(["db", "get", "--db", url, "--tag", "T", "--run", "5", "--out", str(out)]) == 2
    assert "no IOV covering run 5" in capsys.readouterr().err


def test_cli_refuses(tmp_path, capsys):
    db = tmp_path / "c.sqlite"
    f = tmp_path / "c.json"
    f.write_text(json.dumps(_doc()))
    assert main(["db", "put", "--db", str(db), "--tag", "T", "--since", "1", str(f)]) == 0
    g = tmp_path / "g.json"
    g.write_text(json.dumps(_doc(digest=DIG_B)))
    capsys.readouterr()
    assert main(["db", "put", "--db", str(db), "--tag", "T", "--since", "2", str(g)]) == 2
    assert f"{g}: refused: made for geometry" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**_doc(), "covariance": [[1e-6, 0.0]]}))
    assert main(["db", "put", "--db", str(db), "--tag", "T", "--since", "3", str(bad)]) == 2
    assert f"{bad}: covariance[0]: must be a row of 1 numbers" in capsys.readouterr().err
    nodig = tmp_path / "nodig.json"
    d = _doc()
    del d["geometry"]
    nodig.write_text(json.dumps(d))
    assert main(["db", "put", "--db", str(db), "--tag", "T", "--since", "4", str(nodig)]) == 2
    assert "has no geometry digest" in capsys.readouterr().err
    # an output never overwrites an input (the store itself)
    assert main(["db", "get", "--db", str(db), "--tag", "T", "--run", "1", "--out", str(db)]) == 2
    assert "is an input" in capsys.readouterr().err
    assert C.open_store(db).iovs("T") == [(1, None, 1)]
    with pytest.raises(SystemExit):
        main(["db", "put", "--db", str(db), "--tag", "T", "--since", "-3", str(f)])


# --------------------------------------------------------------------------------------
# the update decision
# --------------------------------------------------------------------------------------

def test_decision_chi2_with_the_new_covariance():
    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 4))
    cov = (A @ A.T + np.eye(4)) * 1e-8
    old = constants(0.0, 0.0, cov=cov)
    d = np.array([3e-4, -2e-4, 1e-4, 4e-4])
    new = constants(0.0, 0.0, cov=cov)
    for k, p in enumerate(new["parameters"]):
        a, dof = p.split(".")
        new["alignables"][a]["delta"][dof] += d[k]
    chi2_exact = float(d @ np.linalg.solve(cov, d))
    dec = C.decide(old, new, C.UpdatePolicy(max_chi2=None, max_chi2_ndf=None))
    assert dec["chi2"] == pytest.approx(chi2_exact, rel=1e-9) and dec["ndf"] == 4
    assert dec["deploy"] is False and dec["reasons"] == []
    above = C.decide(old, new, C.UpdatePolicy(max_chi2=0.99 * chi2_exact, max_chi2_ndf=None))
    below = C.decide(old, new, C.UpdatePolicy(max_chi2=1.01 * chi2_exact, max_chi2_ndf=None))
    assert above["deploy"] and not below["deploy"]
    assert above["reasons"][0].startswith("chi2 ")
    per = C.decide(old, new, C.UpdatePolicy(max_chi2_ndf=0.99 * chi2_exact / 4))
    assert per["deploy"] and "chi2/ndf" in per["reasons"][0]
    assert not C.decide(old, new, C.UpdatePolicy(max_chi2_ndf=1.01 * chi2_exact / 4))["deploy"]
    assert C.decide(old, old)["chi2"] == 0.0 and not C.decide(old, old)["deploy"]
    first = C.decide(None, new)
    assert first["deploy"] and first["reasons"][0] == "no constants in use"  # figures: against nominal


def test_decision_named_dofs_sigma_and_limit():
    old = constants(0.0, 0.0, err=0.001)
    new = constants(0.0, 0.0, err=0.001)
    new["alignables"]["B"]["delta"]["Tx"] += 0.0055  # 5.5 errors, 5.5 um
    new["alignables"]["A"]["delta"]["Ty"] += 0.0200  # 20 errors, not named below
    pol = lambda rules: C.UpdatePolicy.from_dict({"max_chi2_ndf": None, "dofs": rules})  # noqa: E731
    d = C.decide(old, new, pol([{"alignables": "B", "dofs": ["Tx"], "sigma": 5}]))
    assert d["deploy"] and d["reasons"] == ["B.Tx: |change| 5.5 sigma > 5 sigma"]
    assert not C.decide(old, new, pol([{"alignables": "B", "dofs": ["Tx"], "sigma": 6}]))["deploy"]
    d = C.decide(old, new, pol([{"alignables": ["B"], "dofs": ["Tx", "Ty"], "limit": 0.005}]))
    assert d["deploy"] and d["reasons"] == ["B.Tx: |change| 0.0055 > limit 0.005"]
    assert {x["parameter"] for x in d["named"]} == {"B.Tx", "B.Ty"}
    assert not C.decide(old, new, pol([{"alignables": "B", "limit": 0.006}]))["deploy"]
    typo = C.decide(old, new, pol([{"alignables": "Bee", "limit": 1e-9}]))
    assert not typo["deploy"] and "update.dofs[0] (Bee: " in typo["warnings"][0]
    assert not C.decide(old, new, pol([{"alignables": "B", "limit": {"Tx": 0.006, "Ty": 1e-6}}]))["deploy"]
    # the unnamed 20-sigma move of A.Ty only counts through a named rule or the chi2
    assert C.decide(old, new, pol([{"alignables": "*", "dofs": ["Ty"], "sigma": 10}]))["deploy"]
    assert C.decide(old, new, C.UpdatePolicy())["deploy"]  # default: chi2/ndf > 10
    # a large error hides a move from the sigma rule, not from the absolute limit
    big = constants(0.0, 0.0, err=0.01)
    big["alignables"]["A"]["delta"]["Tx"] += 0.004
    assert not C.decide(old, big, pol([{"alignables": "A", "dofs": ["Tx"], "sigma": 3}]))["deploy"]
    assert C.decide(old, big, pol([{"alignables": "A", "dofs": ["Tx"], "limit": 0.003}]))["deploy"]


def test_decision_ignores_constrained_directions():
    """A covariance that is singular along a constrained mode (Lagrange: A.Tx + B.Tx fixed)
    gives ndf = rank and no chi2 from a change along that mode."""
    P = np.eye(4)
    u = np.array([1.0, 0.0, 1.0, 0.0]) / np.sqrt(2)
    P -= np.outer(u, u)
    cov = P @ (np.eye(4) * 1e-6) @ P
    old = constants(cov=cov)
    new = constants(cov=cov)
    new["alignables"]["A"]["delta"]["Tx"] += 0.01
    new["alignables"]["B"]["delta"]["Tx"] += 0.01  # along u: the constrained mode
    d = C.decide(old, new)
    assert d["ndf"] == 3 and d["chi2"] == pytest.approx(0.0, abs=1e-6)
    new["alignables"]["B"]["delta"]["Tx"] -= 0.02  # against it: measured
    d = C.decide(old, new)
    assert d["chi2"] == pytest.approx((0.01**2 + 0.01**2) / 1e-6, rel=1e-6) and d["deploy"]


def test_policy_errors(tmp_path):
    with pytest.raises(InputError, match=r"update: unknown key\(s\) \['max_sigma'\]"):
        C.UpdatePolicy.from_dict({"max_sigma": 3})
    with pytest.raises(InputError, match=r"update.dofs\[0\]: needs sigma and/or limit"):
        C.UpdatePolicy.from_dict({"dofs": [{"alignables": "A"}]})
    with pytest.raises(InputError, match=r"update.dofs\[0\].dofs"):
        C.UpdatePolicy.from_dict({"dofs": [{"dofs": ["Tq"], "sigma": 3}]})
    with pytest.raises(InputError, match=r"update.max_chi2_ndf: must be a number > 0"):
        C.UpdatePolicy.from_dict({"max_chi2_ndf": -1})
    cfg = tmp_path / "align.yaml"
    cfg.write_text("dofs: [Tx]\nupdate:\n  max_chi2: 20\n  dofs:\n    - {alignables: 'R*', limit: 0.002}\n")
    p = C.UpdatePolicy.from_config(cfg)
    assert p.max_chi2 == 20 and p.dofs[0]["limit"]["Tz"] == 0.002


# --------------------------------------------------------------------------------------
# geometry digests
# --------------------------------------------------------------------------------------

def test_geometry_digest(tmp_path):
    import copy

    from kfalign import simulate
    from kfalign.io import read_geometry, write_geometry

    g = simulate.telescope(n_planes=4)
    d = geometry_digest(g)
    for name in ("g.yaml", "g.json"):
        write_geometry(g, tmp_path / name)
        assert geometry_digest(read_geometry(tmp_path / name)) == d
    (tmp_path / "o.yaml").write_text((tmp_path / "g.yaml").read_text())
    h = copy.deepcopy(g)
    h.modules[1].resolution = h.modules[1].resolution * 2
    h.name = "other name"
    assert geometry_digest(h) == d  # resolution and name do not change what the constants mean
    h.modules[1].position = h.modules[1].position + np.array([1e-6, 0, 0])
    assert geometry_digest(h) != d
    h = copy.deepcopy(g)
    h.alignables = h.alignables[:-1]
    assert geometry_digest(h) != d


def test_migration_runs_at_open(tmp_path, monkeypatch):
    """An older store is migrated step by step when opened (and its version updated)."""
    import sqlalchemy as sa

    p = tmp_path / "c.sqlite"
    s = C.open_store(p)
    s.put("T", 1, constants(0.01))
    s.close()
    ran = []

    def v1_to_v2(conn):
        conn.execute(sa.text("ALTER TABLE kfalign_payload ADD COLUMN note TEXT"))
        ran.append(1)

    monkeypatch.setattr(C, "SCHEMA_VERSION", 2)
    monkeypatch.setitem(C.MIGRATIONS, 1, v1_to_v2)
    s = C.open_store(p)
    assert ran == [1] and s.get("T", 1).constants["alignables"]["A"]["delta"]["Tx"] == 0.01
    s.close()
    with sa.create_engine(f"sqlite:///{p}").connect() as c:
        assert c.execute(sa.text("SELECT value FROM kfalign_meta WHERE key = 'schema_version'")).scalar() == "2"
        assert "note" in [col["name"] for col in sa.inspect(c).get_columns("kfalign_payload")]
    C.open_store(p).close()
    assert ran == [1]  # once
