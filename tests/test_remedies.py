"""Every remedy that an alignment error prints is in the exact syntax of the --config
YAML: each one is pasted into the config (merged into its sections) and the error must
go away (issue 12, item 2)."""
import re

import pytest
import yaml

from kfalign import cli

PY_GEOMETRY = """\
name: strip-telescope
field: {type: none}
modules:
  - {id: 0, name: plane0, position: [0, 0, 0],   orientation: [0, 0, 0], measurement: pixel, resolution: [0.005, 0.005], x_over_x0: 0.003, bounds: {u: [-20, 20], v: [-10, 10]}}
  - {id: 1, name: plane1, position: [0, 0, 50],  orientation: [0, 0, 0], measurement: pixel, resolution: [0.005, 0.005], x_over_x0: 0.003, bounds: {u: [-20, 20], v: [-10, 10]}}
  - {id: 2, name: plane2, position: [0, 0, 100], orientation: [0, 0, 0], measurement: pixel, resolution: [0.005, 0.005], x_over_x0: 0.003, bounds: {u: [-20, 20], v: [-10, 10]}}
  - {id: 3, name: plane3, position: [0, 0, 150], orientation: [0, 0, 0.1], measurement: strip, resolution: [0.010], x_over_x0: 0.003, bounds: {u: [-20, 20], v: [-10, 10]}}
  - {id: 4, name: plane4, position: [0, 0, 200], orientation: [0, 0, 0], measurement: pixel, resolution: [0.005, 0.005], x_over_x0: 0.003, bounds: {u: [-20, 20], v: [-10, 10]}}
  - {id: 5, name: plane5, position: [0, 0, 250], orientation: [0, 0, 0], measurement: pixel, resolution: [0.005, 0.005], x_over_x0: 0.003, bounds: {u: [-20, 20], v: [-10, 10]}}
"""

REMEDY = re.compile(r"^  ([A-Za-z][A-Za-z ]*?):\s{2,}(\S.*?)(?:\s{3}\(.*\))?$")


def remedies(msg: str) -> dict:
    """label -> the YAML of each remedy line printed under 'Remedies'."""
    lines = msg.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Remedies"))
    out = {}
    for line in lines[start + 1:]:
        m = REMEDY.match(line)
        assert m, f"remedy line not in the documented form: {line!r}"
        out[m.group(1)] = m.group(2)
    return out


def merge(base: dict, extra: dict) -> dict:
    """The remedy merged into the config: mappings merged, lists extended."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        elif isinstance(v, list) and isinstance(out.get(k), list):
            out[k] = out[k] + v
        else:
            out[k] = v
    return out


def run_align(tmp_path, data, config: dict, extra=(), capsys=None):
    cfg = tmp_path / "align.yaml"
    cfg.write_text(yaml.safe_dump(config))
    rc = cli.main(["align", "--geometry", str(data / "geometry.yaml"), "--hits", str(data / "hits.parquet"),
                   "--out", str(tmp_path / "c.json"), "--config", str(cfg), "--iterations", "1",
                   "--no-progress", *extra])
    err = capsys.readouterr().err
    return rc, err


@pytest.fixture(scope="module")
def telescope(tmp_path_factory):
    d = tmp_path_factory.mktemp("tel")
    assert cli.main(["simulate", "--detector", "telescope", "--tracks", "2000", "--seed", "3",
                     "--misalign", "{random: {Tx: 0.01, Ty: 0.01}}", "--out", str(d)]) == 0
    return d


@pytest.fixture(scope="module")
def velo(tmp_path_factory):
    d = tmp_path_factory.mktemp("velo")
    assert cli.main(["simulate", "--detector", "velo", "--alignables", "modules", "--tracks", "3000", "--seed", "3",
                     "--misalign", "{random: {Tx: 0.01, Ty: 0.01}}", "--out", str(d)]) == 0
    return d


@pytest.fixture(scope="module")
def strips(tmp_path_factory):
    d = tmp_path_factory.mktemp("strip")
    (d / "g.yaml").write_text(PY_GEOMETRY)
    assert cli.main(["simulate", "--geometry", str(d / "g.yaml"), "--tracks", "2000", "--seed", "3",
                     "--out", str(d)]) == 0
    return d


def check_all_remedies(tmp_path, data, config, extra, capsys, expect_labels, n_modes):
    rc, err = run_align(tmp_path, data, config, extra, capsys)
    assert rc == 2 and f"{n_modes} unconstrained mode" in err, err
    rem = remedies(err)
    assert set(expect_labels) <= set(rem), rem
    for label, text in rem.items():
        fix = yaml.safe_load(text)
        assert isinstance(fix, dict), (label, text)
        rc2, err2 = run_align(tmp_path, data, merge(config, fix), extra, capsys)
        assert rc2 == 0, f"remedy {label!r} ({text}) did not remove the error:\n{err2}"
        assert "unconstrained" not in err2
    return rem


def test_telescope_remedies_remove_the_modes(tmp_path, telescope, capsys):
    rem = check_all_remedies(tmp_path, telescope, {"dofs": ["Tx", "Ty"]}, (), capsys,
                             ["fix alignables", "survey penalties", "Lagrange", "eigenvalue cut"], 4)
    assert "modes: [Tx, Ty, Szx, Szy]" in rem["Lagrange"]


def test_velo_vertex_remedies_remove_the_modes(tmp_path, velo, capsys):
    # the case: Quick start's align without a config
    rem = check_all_remedies(tmp_path, velo, {"dofs": ["Tx", "Ty", "Rz"]}, ("--vertex-constraint",), capsys,
                             ["fix alignables", "Lagrange", "eigenvalue cut"], 2)
    assert rem["Lagrange"] == "constraints: {lagrange: [{alignables: all, modes: [Tx, Ty]}]}"


def test_strip_mode_without_a_global_mode(tmp_path, strips, capsys):
    # a strip plane's Ty: no global mode matches, so no Lagrange remedy is offered
    rem = check_all_remedies(tmp_path, strips, {"dofs": ["Tx", "Ty", "Rz"],
                                                "constraints": {"fix": ["plane0", "plane5"]}}, (), capsys,
                             ["fix alignables", "survey penalties", "eigenvalue cut"], 1)
    assert "Lagrange" not in rem
    assert "plane3" in rem["fix alignables"]


def test_too_low_eigenvalue_cut_remedy(tmp_path, telescope, capsys):
    config = {"dofs": ["Tx", "Ty"], "solver": {"eigenvalue_cut": 1e-30}}
    rc, err = run_align(tmp_path, telescope, config, (), capsys)
    assert rc == 2 and "survive the eigenvalue cut" in err
    fix = yaml.safe_load(remedies(err)["eigenvalue cut"])
    assert run_align(tmp_path, telescope, merge(config, fix), (), capsys)[0] == 0


def test_lagrange_syntax_error_shows_working_syntax(tmp_path, velo, capsys):
    # the remedy text of the issue, pasted as it was printed before, is rejected with an example that works
    config = {"dofs": ["Tx", "Ty", "Rz"], "constraints": {"lagrange": ["Tx", "Ty"]}}
    rc, err = run_align(tmp_path, velo, config, ("--vertex-constraint",), capsys)
    assert rc == 2 and "constraints.lagrange[0]" in err
    example = err.split("e.g. ", 1)[1].strip()
    fixed = merge({"dofs": ["Tx", "Ty", "Rz"]}, yaml.safe_load(example))
    assert run_align(tmp_path, velo, fixed, ("--vertex-constraint",), capsys)[0] == 0


@pytest.fixture(scope="module")
def rigid(tmp_path_factory):
    from kfalign import simulate as S
    from kfalign.io import write_geometry, write_hits

    d = tmp_path_factory.mktemp("rigid")
    geo = S.telescope(n_planes=8, x_over_x0=0.0)
    hits, _ = S.simulate_tracks(geo, 3000, seed=9, divergence=0.05)
    write_geometry(geo, d / "geometry.yaml")
    write_hits(hits, d / "hits.parquet")
    return d


def test_nine_modes_of_a_free_rigid_telescope(tmp_path, rigid, capsys):
    rem = check_all_remedies(tmp_path, rigid, {}, (), capsys,
                             ["fix alignables", "survey penalties", "Lagrange", "eigenvalue cut"], 9)
    assert "modes: [Tx, Ty, Tz, Rz, Szx, Szy, Szz, Rx, Ry]" in rem["Lagrange"]


def test_sparse_singular_remedy_gives_the_eigen_analysis(tmp_path, telescope, capsys):
    # the sparse solver cannot name modes; its message points to the dense solver in config syntax
    config = {"dofs": ["Tx", "Ty"], "solver": {"sparse": True}}
    rc, err = run_align(tmp_path, telescope, config, (), capsys)
    assert rc == 2 and "singular" in err
    m = re.search(r"config: (solver: \{sparse: false\})", err)
    assert m, err
    rc2, err2 = run_align(tmp_path, telescope, merge(config, yaml.safe_load(m.group(1))), (), capsys)
    assert rc2 == 2 and "4 unconstrained modes" in err2 and "Remedies" in err2   # now named, with remedies
