"""Property-based fuzzing (hypothesis) of the readers, the config, the API and the CLI: any input
gives a result or an InputError (kfalign.errors), never another exception.

Profiles (KFALIGN_FUZZ): "ci" (default; few examples, seconds, part of `make test`) and "long"
(`make fuzz`: thousands of examples per target). KFALIGN_FUZZ_EXAMPLES overrides the count."""
import json
import os
import string

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from kfalign import mille  # noqa: E402
from kfalign import simulate as S  # noqa: E402
from kfalign.align import AlignConfig  # noqa: E402
from kfalign.cli import main  # noqa: E402
from kfalign.errors import InputError  # noqa: E402
from kfalign.fit import FitOptions, prepare  # noqa: E402
from kfalign.io import (Hits, geometry_to_dict, read_constants, read_geometry, read_hits,  # noqa: E402
                        write_constants, write_geometry, write_hits)

_PROFILE = os.environ.get("KFALIGN_FUZZ", "ci")
_N = {"ci": 25, "long": 2000}.get(_PROFILE, 25)
if os.environ.get("KFALIGN_FUZZ_EXAMPLES"):
    _N = int(os.environ["KFALIGN_FUZZ_EXAMPLES"])
_COMMON = dict(deadline=None, derandomize=_PROFILE == "ci", database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                      HealthCheck.data_too_large])
FAST = settings(max_examples=_N, **_COMMON)
SLOW = settings(max_examples=max(4, _N // 5), **_COMMON)  # each example runs a command


def result_or_input_error(fn, *a, **kw):
    try:
        return fn(*a, **kw)
    except InputError as e:
        assert str(e)  # a message, never empty
        return None


# ------------------------------------------------------------------------------------------
# documents: JSON-like values, with the config's and the geometry's keys more likely than others

_KEYS = list(AlignConfig.KEYS) + ["fix", "lagrange", "survey", "track_chi2_ndf", "min_hits", "max_iterations",
                                   "delta_chi2_per_dof", "accelerate", "method", "gradient", "momentum", "mass",
                                   "seed_sigma", "material", "max_hits_per_track", "alignables", "modes", "value",
                                   "sigma", "name", "modules", "frame", "beam_spot", "min_tracks", "max_tracks",
                                   "id", "position", "rotation", "orientation", "measurement", "resolution",
                                   "bounds", "x_over_x0", "type", "B", "u", "v"]
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70), st.floats(allow_nan=True),
                     st.text(max_size=8), st.sampled_from(["all", "mod00", "Tx", "Tx,Ty", "1e-3", "three", "pixel",
                                                           "local", "ldlt", "marginal", "nan", "-1"]))
_json = st.recursive(_scalars, lambda c: st.one_of(
    st.lists(c, max_size=4),
    st.dictionaries(st.one_of(st.sampled_from(_KEYS), st.text(max_size=6)), c, max_size=5)), max_leaves=20)


@FAST
@given(doc=_json)
def test_fuzz_config_documents(doc):
    c = result_or_input_error(AlignConfig.from_dict, doc, "fuzz.yaml")
    assert c is None or isinstance(c, AlignConfig)


_config_doc = st.fixed_dictionaries({}, optional={
    "dofs": st.one_of(st.sampled_from(["Tx,Ty", ["Tx", "Rz"], "Tq"]), _scalars),
    "constraints": st.fixed_dictionaries({}, optional={"fix": st.one_of(_scalars, st.lists(_scalars, max_size=3)),
                                                       "lagrange": _json, "survey": _json}),
    "cuts": st.dictionaries(st.sampled_from(["track_chi2_ndf", "track_chi2_ndf_ceiling", "min_hits"]), _scalars),
    "convergence": st.dictionaries(st.sampled_from(["max_iterations", "delta_chi2_per_dof", "max_mode_chi2",
                                                    "max_step_sigma", "accelerate"]), _scalars),
    "solver": st.dictionaries(st.sampled_from(["eigenvalue_cut", "precondition", "local", "sparse", "method",
                                               "gradient"]), _scalars),
    "fit": st.dictionaries(st.sampled_from(["momentum", "mass", "max_iterations", "tol_chi2", "seed_sigma",
                                            "material", "max_hits_per_track"]), _scalars),
    "vertex": st.one_of(st.just(True), st.dictionaries(st.sampled_from(["max_chi2_ndf", "min_tracks", "max_tracks",
                                                                        "beam_spot", "mass"]), _json)),
})


@FAST
@given(doc=_config_doc)
def test_fuzz_config_structured(doc):
    result_or_input_error(AlignConfig.from_dict, doc, "fuzz.yaml")


@FAST
@given(text=st.one_of(st.text(max_size=300), st.sampled_from([
    "modules: [{id: 0, position: [0, 0, 0], orientation: [0, 0, 0], measurement: pixel, resolution: [1e-3, 1e-3]}]",
    "modules: [{id: 0, position: [0, 0, 0], rotation: [[1, 0, 0], [0, 1, 0], [0, 0, 1]], measurement: strip, "
    "resolution: 0.01}, {id: 0}]",
    "name: x\nmodules:\n- &a {id: 1}\n- *a\n"])))
def test_fuzz_geometry_yaml_text(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("geo") / "g.yaml"
    p.write_text(text, encoding="utf-8", errors="surrogatepass")
    result_or_input_error(read_geometry, p)


def _dump(doc, flow):
    import yaml

    try:
        return yaml.safe_dump(doc, default_flow_style=flow, allow_unicode=True)
    except yaml.YAMLError:
        return "x"


@FAST
@given(text=st.one_of(st.text(max_size=200), st.builds(_dump, _json, st.booleans()),
                      st.sampled_from(["a: 1e-3\nb: [0x1f, 0o17, -2_000, .inf, yes, ~, '3']\n", "a: &x 1\nb: *x\n",
                                       "a: 1\na: 2\n", "<<: {a: 1}\n", "a: !!str 1\n", "a: 1\n---\nb: 2\n"])))
def test_fuzz_fast_yaml_is_the_full_loader(text):
    """The event-built reading of plain YAML (kfalign.io._fast_yaml) gives what the full loader gives."""
    import yaml

    from kfalign import io as kio

    try:
        fast = kio._fast_yaml(text)
    except (kio._NotPlain, yaml.YAMLError, TypeError, ValueError, RecursionError):
        return  # read by the full loader instead
    assert repr(fast) == repr(yaml.load(text, Loader=kio._Loader))


# YAML's syntax in pieces: the places where yaml-rust2 (YAML 1.2, the extension's reader) and
# libyaml (YAML 1.1, the full loader) might read the same text differently
_YAML_PIECES = [
    "a", "b", "c d", "1", "-1", "1e3", "0x1f", "0o17", "1_000", "~", "null", "true", "yes", "=", "é", "x:y", "-x",
    ".inf", ".nan", "2001-12-14", " ", "  ", "\n", "\n", "\n  ", "\n    ", "\n- ", "- ", "-", ": ", ":", ",", ", ",
    "[", "]", "{", "}", "[]", "{}", "#", " #c", "'", '"', "'q'", '"q"', "'it''s'", '"\\n"', '"\\x41"', '"\\u00e9"',
    '"\\\n"', '"a\nb"', "'a\n\n b'", "|", ">", "|-", ">+", "|2", "| ", "> \n", "---", "...", "--- ", "\\", "''",
    '""', "a:", "a: b", "k: v\n", "- a\n", "  - b\n", "\n\n", " \n", "0", "00", "+1", "1.5", "_", "<<", "a b: c",
    "-- ", "- - ", "[a, b]", "{a: b}", "{a}", "[a: b]", ":x", "#x\n", "a#b", "a #b", "]: ", "}: ", "\n---\n",
    "--- a", "a: 'x\n  y'", '"a\\\n  b"', " - ", "\n -", "\n  a: b", "\n  - c", "a:\n", "- {", "- [",
    "\u00e9: x", "'': a", '"": b', "\u4e2d", "\U0001f600", "\n   ", " \n  ", "a:b", "[a:b]", "{a:b}", '{"a":b}',
    "x\n  y", "-\n", "- -", "\u00a0", "  # c\n", "\t", "\r\n", "\ufeff", "&x ", "*x", "!!str ", "! ", "? ",
    "%YAML 1.1\n", "@", "`", "\x85", "\u2028",
]
_yaml_pieces = st.lists(st.sampled_from(_YAML_PIECES), min_size=1, max_size=40).map("".join)

# hand-written: what a geometry or a config may hold, and what the fast readers must leave alone
_YAML_CASES = [
    "modules:\n  - id: 0\n    position: [0.0, 0.0, 1.5e-3]\n    measurement: pixel\n  - {id: 1, position: [0, 0, 1]}\n",
    "a: [1, [2, []], {}]\nb: {c: {d: {}}, e: []}\n", "a:\n- 1\n- - 2\n  - 3\n- {x: y}\n",
    "text: |\n  line one\n  line two\n", "text: >\n  folded\n  lines\n\n  para\n", "t: |-\n  x\n", "t: >+\n  x\n\n",
    "a: 1 # comment\n# whole line\nb: 2\n", "a:\nb: ~\nc: null\nd: ''\n", "e: {}\nf: []\ng: {h: {}}\n",
    "name: \u00e9t\u00e9 \u4e2d \U0001f600\n'\u00e9': \"\\u00e9\\x41\"\n", "1: a\n2.5: b\n-3: c\nfalse: d\n~: e\n", "1: a\ntrue: b\n",
    "? a\n: b\n", "? [a, b]\n: c\n", "[a, b]: c\n", "a:\tb\n", "a: 1\r\nb: 2\r\n", "\ufeffa: 1\n", "42\n", "'x'\n",
    "", "# only a comment\n", "---\n", "--- 1\n", "---\na: 1\n...\n", "a: 1\n---\nb: 2\n", "...\n", "a: 1\na: 2\n",
    "a: 1\n1: b\n1.0: c\n", "a: &x 1\nb: *x\n", "base: &b {x: 1}\nc:\n  <<: *b\n", "<<: {a: 1}\n",
    "a: !!str 1\n", "a: ! 1\n", "a: !foo 1\n", "%YAML 1.1\n---\na: 1\n", ": a\n", "{: a}\n", "a: b: c\n",
    "a: 'multi\n  line'\nb: \"x\\\n  y\"\nc: plain\n  continued\n", "a: 0x1f\nb: 0o17\nc: -2_000\nd: .inf\ne: yes\n",
    "a: 2001-12-14\n", "a: 1e-3\nb: 1E3\nc: 1.0e+3\nd: .5\ne: 5.\n", "- " * 50 + "x\n", "[" * 300 + "]" * 300,
    "k: " + "x" * 300 + "\n", "x" * 300 + ": 1\n", '"' + "y" * 1100 + '": 1\n', "a: b #c\n  #d\n",
]


def _rust_yaml_or_defer(text):
    """The extension's YAML reader (io._rust_yaml) either leaves the text to the other readers or
    gives what the full loader gives."""
    import yaml

    from kfalign import io as kio

    if kio._rust_parse_plain_yaml is None:
        pytest.skip("the extension has no YAML reader")
    try:
        fast = kio._rust_yaml(text)
    except (kio._NotPlain, ValueError):
        return  # read by _fast_yaml or the full loader instead
    assert repr(fast) == repr(yaml.load(text, Loader=kio._Loader))


@pytest.mark.parametrize("text", _YAML_CASES)
def test_rust_yaml_cases_are_the_full_loader(text):
    _rust_yaml_or_defer(text)


@settings(max_examples=max(300, _N), **_COMMON)
@given(text=st.one_of(_yaml_pieces, st.text(max_size=200), st.builds(_dump, _json, st.booleans()),
                      st.sampled_from(_YAML_CASES)))
def test_fuzz_rust_yaml_is_the_full_loader(text):
    """The extension's reading of plain YAML gives what the full loader gives (or defers)."""
    _rust_yaml_or_defer(text)


@FAST
@given(text=st.one_of(_yaml_pieces, st.sampled_from(_YAML_CASES)))
def test_fuzz_fast_yaml_pieces_are_the_full_loader(text):
    """The same pieces through _fast_yaml, the reader behind the extension's."""
    import yaml

    from kfalign import io as kio

    try:
        fast = kio._fast_yaml(text)
    except (kio._NotPlain, yaml.YAMLError, TypeError, ValueError, RecursionError):
        return
    assert repr(fast) == repr(yaml.load(text, Loader=kio._Loader))


@FAST
@given(text=st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
def test_fuzz_config_yaml_text(tmp_path_factory, text):
    p = tmp_path_factory.mktemp("cfg") / "a.yaml"
    p.write_text(text, encoding="utf-8", errors="surrogatepass")
    result_or_input_error(AlignConfig.from_yaml, p)


# ------------------------------------------------------------------------------------------
# the contract's files: valid documents with one leaf or key replaced


def _paths(x, prefix=()):
    yield prefix
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            yield from _paths(v, prefix + (i,))


def _replace(doc, path, value):
    if not path:
        return value
    doc = json.loads(json.dumps(doc))
    cur = doc
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = value
    return doc


_GEO = geometry_to_dict(S.telescope(n_planes=4))
_GEO["constraints"] = {"fix": ["mod00"]}
_GEO_PATHS = list(_paths(_GEO))


@FAST
@given(path=st.sampled_from(_GEO_PATHS), value=_json, ext=st.sampled_from([".json", ".yaml"]))
def test_fuzz_geometry(tmp_path_factory, path, value, ext):
    doc = _replace(_GEO, path, value)
    p = tmp_path_factory.mktemp("geo") / f"g{ext}"
    try:
        text = json.dumps(doc, allow_nan=True)
    except (TypeError, ValueError):
        return
    p.write_text(text)
    g = result_or_input_error(read_geometry, p)
    if g is not None:  # what reads also sets up an alignment run, or says why not
        from kfalign.align import setup_run

        result_or_input_error(setup_run, g, AlignConfig())


_CONST = {"format": "alignment-constants/1",
          "alignables": {"A": {"delta": {"Tx": 0.1, "Rz": 0.001}, "error": {"Tx": 0.01}}, "B": {"delta": {}}},
          "parameters": ["A.Tx", "B.Ty"], "covariance": [[1.0, 0.1], [0.1, 2.0]],
          "geometry": {"name": "g", "digest": "sha256:" + "0" * 64}}
_CONST_PATHS = list(_paths(_CONST))


@FAST
@given(path=st.sampled_from(_CONST_PATHS), value=_json)
def test_fuzz_constants(tmp_path_factory, path, value):
    doc = _replace(_CONST, path, value)
    p = tmp_path_factory.mktemp("const") / "c.json"
    try:
        p.write_text(json.dumps(doc, allow_nan=True))
    except (TypeError, ValueError):
        return
    c = result_or_input_error(read_constants, p)
    if c is not None:  # what reads, writes and reads back the same
        q = p.with_name("d.json")
        write_constants(q, c["alignables"], c["parameters"], c["covariance"], geometry=c["geometry"])
        assert read_constants(q)["alignables"] == c["alignables"]


# ------------------------------------------------------------------------------------------
# the hits: API columns of any dtype and shape, and files of any bytes

_GEO4 = S.telescope(n_planes=4)
_dtypes = st.sampled_from([np.int8, np.int32, np.int64, np.uint64, np.float32, np.float64, np.complex128, bool,
                           object, "U3"])


@st.composite
def _column(draw, n):
    dt = draw(_dtypes)
    shape = draw(st.sampled_from([(n,), (n,), (n,), (n, 2), (max(n - 1, 0),), ()]))
    vals = draw(st.lists(st.one_of(st.integers(-(2**40), 2**40), st.floats(), st.sampled_from([0, 1, 2, 3, -1])),
                         min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    try:
        with np.errstate(all="ignore"):
            return np.array(vals, dtype=object).astype(dt).reshape(shape)
    except (ValueError, TypeError, OverflowError):
        return np.zeros(shape, np.float64)


@st.composite
def _hits_cols(draw):
    n = draw(st.integers(0, 12))
    cols = {}
    for c in Hits.COLUMNS:
        if c in ("event", "track", "module", "u", "v") or draw(st.booleans()):
            good = {"event": np.arange(n) // 4, "track": np.zeros(n, np.int64), "module": np.arange(n) % 4,
                    "u": np.zeros(n), "v": np.zeros(n), "sigma_u": np.full(n, 0.01), "sigma_v": np.full(n, 0.01),
                    "p": np.full(n, 5.0), "q": np.ones(n, np.int8), "vertex": np.zeros(n, np.int64)}[c]
            cols[c] = draw(st.one_of(st.just(good), _column(n)))
    return cols


@FAST
@given(cols=_hits_cols())
def test_fuzz_hits_api(cols):
    h = result_or_input_error(Hits, **cols)
    if h is not None and result_or_input_error(prepare, _GEO4, h, FitOptions()) is not None:
        import kfalign

        res = result_or_input_error(kfalign.fit, _GEO4, h, threads=1)
        if res is not None:  # every track has a status, and a failed one no chi2
            assert len(res.tracks["status"]) == len(np.unique(np.stack([h.event, h.track]), axis=1).T)


@FAST
@given(data=st.binary(max_size=300))
def test_fuzz_hits_file_bytes(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("hits") / "h.parquet"
    p.write_bytes(data)
    result_or_input_error(read_hits, p, geometry=_GEO4, strict=True)


@pytest.fixture(scope="module")
def parquet_bytes(tmp_path_factory):
    p = tmp_path_factory.mktemp("pq") / "h.parquet"
    write_hits(S.simulate_tracks(_GEO4, 5, seed=1)[0], p)
    return p.read_bytes()


@FAST
@given(pos=st.integers(0, 10**6), byte=st.integers(0, 255), cut=st.booleans())
def test_fuzz_hits_file_damaged(tmp_path_factory, parquet_bytes, pos, byte, cut):
    b = bytearray(parquet_bytes)
    pos %= len(b)
    if cut:
        b = b[:pos]
    else:
        b[pos] = byte
    p = tmp_path_factory.mktemp("hits") / "h.parquet"
    p.write_bytes(bytes(b))
    h = result_or_input_error(read_hits, p, geometry=_GEO4)
    if h is not None:
        result_or_input_error(prepare, _GEO4, h, FitOptions())


# ------------------------------------------------------------------------------------------
# Millepede binaries


def _records(draw):
    out = bytearray()
    for _ in range(draw(st.integers(1, 3))):
        n = draw(st.integers(1, 6))
        double = draw(st.booleans())
        reals = np.array(draw(st.lists(st.floats(width=64 if double else 32), min_size=n, max_size=n)),
                         np.float64 if double else np.float32)
        ints = np.array(draw(st.lists(st.integers(-3, 12), min_size=n, max_size=n)), np.int32)
        nw = np.array([-2 * n if double else 2 * n], np.int32)
        rec = nw.tobytes() + reals.tobytes() + ints.tobytes()
        if draw(st.booleans()):  # the Fortran framing
            m = np.array([len(rec)], np.int32).tobytes()
            rec = m + rec + m
        out += rec
    return bytes(out)


@FAST
@given(data=st.one_of(st.binary(max_size=200), st.composite(lambda draw: _records(draw))()))
def test_fuzz_read_mille(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("mille") / "m.bin"
    p.write_bytes(data)
    recs = result_or_input_error(lambda: list(mille.read_mille(p)))
    for rec in recs or []:
        for m in rec:
            assert m.sigma > 0


# ------------------------------------------------------------------------------------------
# the CLI: a small alignment with hostile option values and configs


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    geo = S.telescope(n_planes=5)
    write_geometry(geo, d / "g.yaml")
    write_hits(S.simulate_tracks(geo, 60, seed=3)[0], d / "h.parquet")
    return d


_opt = st.one_of(st.sampled_from(["0", "-1", "1", "100000", "1e3", "", "nan", "Tx,Tq", "Tx", "-", "--", "2"]),
                 st.text(alphabet=string.printable, max_size=6))


@SLOW
@given(threads=_opt, dofs=_opt, iterations=_opt, cfg=_config_doc, out=st.sampled_from(["c.json", "h.parquet", "g.yaml",
                                                                                      "no/such/c.json", "."]))
def test_fuzz_cli_align(cli_files, capsys, threads, dofs, iterations, cfg, out):
    d = cli_files
    (d / "a.yaml").write_text(json.dumps(cfg, default=str) if cfg else "{}")
    args = ["align", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out", str(d / out),
            "--config", str(d / "a.yaml"), "--threads", threads, "--dofs", dofs, "--iterations", iterations,
            "--no-progress"]
    before = (d / "h.parquet").read_bytes(), (d / "g.yaml").read_bytes()
    try:
        rc = main(args)
    except SystemExit as e:  # argparse: a usage error, rc 2
        rc = e.code
    capsys.readouterr()
    assert rc in (0, 2)
    assert ((d / "h.parquet").read_bytes(), (d / "g.yaml").read_bytes()) == before  # inputs intact


@SLOW
@given(threads=_opt, momentum=_opt, out=st.sampled_from(["f", "h.parquet", "g.yaml", "no/such/f"]))
def test_fuzz_cli_fit(cli_files, capsys, threads, momentum, out):
    d = cli_files
    args = ["fit", "--geometry", str(d / "g.yaml"), "--hits", str(d / "h.parquet"), "--out", str(d / out),
            "--threads", threads, "--momentum", momentum, "--no-progress"]
    before = (d / "h.parquet").read_bytes()
    try:
        rc = main(args)
    except SystemExit as e:
        rc = e.code
    capsys.readouterr()
    assert rc in (0, 2)
    assert (d / "h.parquet").read_bytes() == before
