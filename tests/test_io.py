"""Tests of kfalign.io against the data contract (spec/formats.md)."""
from __future__ import annotations

import copy
import json
import math
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from kfalign.errors import InputError
from kfalign.geometry import DOFS, Geometry, Module, rotation_from_orientation
from kfalign.io import (
    Hits,
    bad_hits_mask,
    check_hits,
    geometry_to_dict,
    read_constants,
    read_geometry,
    read_hits,
    write_constants,
    write_geometry,
    write_hits,
)

# ---------------------------------------------------------------------------
# geometry

ROT_Z90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # u = global y... columns: u=(0,1,0), v=(-1,0,0)


def full_geometry_doc() -> dict:
    """Every key of the contract, all four measurement types, both kinds of bounds."""
    return {
        "name": "full-telescope",
        "field": {"type": "constant", "B": [0.0, 0.1, 1.1]},
        "modules": [
            {
                "id": 0,
                "position": [0.0, 0.0, 0.0],
                "orientation": [0.01, -0.02, 0.3],
                "measurement": "pixel",
                "resolution": [0.004, 0.0045],
                "x_over_x0": 0.0032,
                "bounds": {"u": [-10, 10], "v": [-5, 5]},
            },
            {
                "id": 3,
                "name": "stereo",
                "position": [0.1, -0.2, 100.0],
                "rotation": ROT_Z90,
                "measurement": "strip",
                "resolution": 0.02,  # scalar accepted for 1-D types
                "bounds": {"u": [-20.0, 20.0]},
            },
            {
                "id": 7,
                "position": [0, 0, 200],
                "orientation": [0, 0, 0],
                "measurement": "radial",
                "resolution": [0.01],
                "x_over_x0": 0.001,
                "bounds": {"r": [8.2, 42], "phi": [-1.8, 1.8]},
            },
            {
                "id": 12,
                "position": [0, 0, 300.5],
                "orientation": [0, 0, 1.234567890123456],
                "measurement": "azimuthal",
                "resolution": [1e-4],
                "bounds": {"phi": [-3.0, 3.0]},
            },
        ],
        "scatterers": [
            {"position": [0, 0, -300], "orientation": [0, 0, 0], "x_over_x0": 0.01},
            {
                "position": [0, 0, 150],
                "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                "x_over_x0": 0.05,
                "bounds": {"r": [0, 50]},
            },
        ],
        "alignables": [
            {"name": "mod00", "modules": [0], "dofs": ["Tx", "Ty", "Tz", "Rx", "Ry", "Rz"], "frame": "local"},
            {"name": "downstream", "modules": [7, 3, 12], "dofs": ["Rz", "Tx", "Ty"], "frame": "global"},
            {"name": "only12", "modules": [12]},
        ],
        "constraints": {"fix": ["mod00"], "survey": {"note": "kept as given", "values": [1, 2.5]}},
    }


def write_doc(path, doc):
    if str(path).endswith(".json"):
        path.write_text(json.dumps(doc))
    else:
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def assert_geometry_equal(a: Geometry, b: Geometry):
    assert a.name == b.name
    assert (a.field is None) == (b.field is None)
    if a.field is not None:
        assert np.array_equal(a.field, b.field)
    assert len(a.modules) == len(b.modules)
    for m, n in zip(a.modules, b.modules):
        assert (m.id, m.measurement, m.x_over_x0, m.bounds, m.name) == (n.id, n.measurement, n.x_over_x0, n.bounds, n.name)
        assert np.array_equal(m.position, n.position)
        assert np.array_equal(m.rotation, n.rotation)  # exact, not approximate
        assert np.array_equal(m.resolution, n.resolution)
        assert m.position.dtype == m.rotation.dtype == m.resolution.dtype == np.float64
    assert len(a.scatterers) == len(b.scatterers)
    for s, t in zip(a.scatterers, b.scatterers):
        assert np.array_equal(s.position, t.position) and np.array_equal(s.rotation, t.rotation)
        assert (s.x_over_x0, s.bounds) == (t.x_over_x0, t.bounds)
    assert a.alignables == b.alignables
    assert a.constraints == b.constraints


def test_read_full_geometry(tmp_path):
    g = read_geometry(write_doc(tmp_path / "geom.yaml", full_geometry_doc()))
    assert g.name == "full-telescope"
    assert g.source == str(tmp_path / "geom.yaml")
    assert g.field.shape == (3,) and g.field.dtype == np.float64 and list(g.field) == [0.0, 0.1, 1.1]
    assert [m.id for m in g.modules] == [0, 3, 7, 12]
    assert [m.measurement for m in g.modules] == ["pixel", "strip", "radial", "azimuthal"]
    m0, m3, m7, m12 = g.modules
    assert np.array_equal(m0.rotation, rotation_from_orientation(0.01, -0.02, 0.3))
    assert m0.rotation.shape == (3, 3) and m0.position.shape == (3,)
    assert np.array_equal(m3.rotation, np.array(ROT_Z90))
    assert m3.resolution.shape == (1,) and m3.resolution[0] == 0.02
    assert m0.resolution.tolist() == [0.004, 0.0045]
    assert m3.x_over_x0 == 0.0 and m0.x_over_x0 == 0.0032
    assert m0.bounds == {"u": (-10.0, 10.0), "v": (-5.0, 5.0)}
    assert m3.bounds == {"u": (-20.0, 20.0)}
    assert m7.bounds == {"r": (8.2, 42.0), "phi": (-1.8, 1.8)}
    assert m12.bounds == {"phi": (-3.0, 3.0)}
    assert m3.name == "stereo"
    assert len(g.scatterers) == 2 and g.scatterers[1].bounds == {"r": (0.0, 50.0)}
    assert g.scatterers[0].position.tolist() == [0, 0, -300]
    down = g.alignable("downstream")
    assert down.modules == [7, 3, 12]  # order kept: "local" frame is that of the first module
    assert down.dofs == ["Tx", "Ty", "Rz"]  # canonical order
    assert down.frame == "global"
    assert g.alignable("only12").dofs == list(DOFS) and g.alignable("only12").frame == "local"
    assert g.constraints == {"fix": ["mod00"], "survey": {"note": "kept as given", "values": [1, 2.5]}}


def test_orientation_convention(tmp_path):
    doc = full_geometry_doc()
    doc["modules"][0]["orientation"] = [0, 0, math.pi / 2]  # Rz(90 deg): u axis -> global y
    g = read_geometry(write_doc(tmp_path / "g.yaml", doc))
    assert np.allclose(g.modules[0].rotation[:, 0], [0, 1, 0])
    assert np.allclose(g.modules[0].rotation[:, 2], [0, 0, 1])
    a, b, c = 0.3, -0.2, 0.1
    doc["modules"][0]["orientation"] = [a, b, c]
    g = read_geometry(write_doc(tmp_path / "g.yaml", doc))
    Rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    Ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    Rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    assert np.allclose(g.modules[0].rotation, Rz @ Ry @ Rx)


@pytest.mark.parametrize("src_ext", ["yaml", "json"])
@pytest.mark.parametrize("dst_ext", ["yaml", "yml", "json"])
def test_geometry_round_trip(tmp_path, src_ext, dst_ext):
    g = read_geometry(write_doc(tmp_path / f"in.{src_ext}", full_geometry_doc()))
    out = tmp_path / f"out.{dst_ext}"
    write_geometry(g, out)
    g2 = read_geometry(out)
    assert_geometry_equal(g, g2)
    assert g2.source == str(out)
    out2 = tmp_path / f"again.{dst_ext}"
    write_geometry(g2, out2)
    assert out.read_text() == out2.read_text()
    if dst_ext == "json":
        json.loads(out.read_text())  # plain JSON
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_geometry_round_trip_programmatic(tmp_path):
    """A Geometry built in code (awkward floats, numpy ints, strings that look like numbers)."""
    rng = np.random.default_rng(1)
    mods = []
    for i in range(5):
        R = rotation_from_orientation(*rng.normal(size=3))
        mods.append(Module(id=np.int64(i * 10), position=rng.normal(size=3) * 1e3, rotation=R,
                           measurement="pixel", resolution=np.array([1e-3 / 3, 7e-17]),
                           x_over_x0=1 / 3, name=["yes", "1e-3", "010", "null", "x"][i]))  # fmt: skip
    g = Geometry(name="0.5", modules=mods, field=np.array([1e-300, -0.0, 2 / 3]))
    assert [a.name for a in g.alignables] == ["yes", "1e-3", "010", "null", "x"]
    for ext in ("yaml", "json"):
        write_geometry(g, tmp_path / f"g.{ext}")
        g2 = read_geometry(tmp_path / f"g.{ext}")
        assert_geometry_equal(g, g2)
        assert all(isinstance(m.id, int) for m in g2.modules)
    assert isinstance(geometry_to_dict(g)["modules"][0]["id"], int)


def test_contract_example(tmp_path):
    """The contract's example, verbatim except that fix names only the alignable that exists."""
    text = """\
name: my-telescope
field: {type: none}            # or {type: constant, B: [0, 0, 1.1]}  (tesla)
modules:
  - id: 0                      # unique integer, used by the hits table
    position: [0.0, 0.0, 0.0]
    orientation: [0.0, 0.0, 0.0]
    measurement: pixel         # pixel | strip | radial | azimuthal
    resolution: [0.004, 0.004] # sigma per measured coordinate
    x_over_x0: 0.0032          # material of the plane
    bounds: {u: [-10, 10], v: [-5, 5]}     # optional acceptance; or {r: [8.2, 42], phi: [-1.8, 1.8]}
scatterers:                    # optional material planes without measurement
  - position: [0, 0, -300]
    orientation: [0, 0, 0]
    x_over_x0: 0.01
alignables:                    # what the alignment may move; default: every module, all six dofs
  - name: mod00
    modules: [0]
    dofs: [Tx, Ty, Tz, Rx, Ry, Rz]
    frame: local
constraints:                   # optional
  fix: [mod00]
"""
    p = tmp_path / "example.yaml"
    p.write_text(text)
    g = read_geometry(p)
    assert g.field is None and g.state_dim == 4
    assert g.modules[0].bounds == {"u": (-10.0, 10.0), "v": (-5.0, 5.0)}
    assert g.constraints["fix"] == ["mod00"]
    assert np.array_equal(g.modules[0].rotation, np.eye(3))


def test_geometry_defaults(tmp_path):
    doc = {"modules": [
        {"id": 0, "position": [0, 0, 0], "orientation": [0, 0, 0], "measurement": "pixel", "resolution": [1e-3, 1e-3]},
        {"id": 7, "position": [0, 0, 1], "orientation": [0, 0, 0], "measurement": "strip", "resolution": [1e-3]},
        {"id": 123, "position": [0, 0, 2], "orientation": [0, 0, 0], "measurement": "strip", "resolution": [1e-3],
         "name": "big"},
    ]}  # fmt: skip
    g = read_geometry(write_doc(tmp_path / "tele.yaml", doc))
    assert g.name == "tele"  # the file's stem
    assert g.field is None and g.scatterers == [] and g.constraints == {}
    assert [a.name for a in g.alignables] == ["mod00", "mod07", "big"]
    assert all(a.dofs == list(DOFS) and a.frame == "local" for a in g.alignables)
    assert [m.x_over_x0 for m in g.modules] == [0.0, 0.0, 0.0]
    assert all(m.bounds is None for m in g.modules)
    doc["field"] = {"type": "none", "B": [0, 0, 1]}  # type none: B ignored
    assert read_geometry(write_doc(tmp_path / "t2.json", doc)).field is None


def test_yaml_numbers_follow_yaml_1_2(tmp_path):
    """4e-3 is a number (YAML 1.1 would read a string) and 010 is decimal 10 (not octal 8)."""
    p = tmp_path / "g.yaml"
    p.write_text("modules:\n- {id: 010, position: [0, 0, 1E2], orientation: [0, 0, 0], measurement: strip,"
                 " resolution: 4e-3, x_over_x0: .5e-2}\n")  # fmt: skip
    m = read_geometry(p).modules[0]
    assert m.id == 10 and m.position[2] == 100.0 and m.resolution[0] == 0.004 and m.x_over_x0 == 0.005


def test_json_content_in_yaml_file(tmp_path):
    p = tmp_path / "geom.yml"
    p.write_text(json.dumps(full_geometry_doc(), indent="\t"))  # tabs: not valid YAML, valid JSON
    assert read_geometry(p).name == "full-telescope"


# --- geometry errors: (mutation of the full document, substrings the message must contain)


def _mod(i, **kv):
    def f(d):
        for k, v in kv.items():
            if v is _DEL:
                del d["modules"][i][k]
            else:
                d["modules"][i][k] = v
    return f


_DEL = object()


def _set(path, value):
    def f(d):
        obj = d
        for k in path[:-1]:
            obj = obj[k]
        if value is _DEL:
            del obj[path[-1]]
        else:
            obj[path[-1]] = value
    return f


GEOMETRY_ERRORS = {
    "resolution_negative": (_mod(2, resolution=[-0.01]), ["modules[2] (id 7): resolution[0] must be > 0, got -0.01"]),
    "resolution_zero_scalar": (_mod(1, resolution=0), ["modules[1] (id 3): resolution must be > 0, got 0.0"]),
    "resolution_length": (_mod(0, resolution=[0.004]), ["modules[0] (id 0)", "resolution", "2 numbers", "pixel"]),
    "resolution_scalar_pixel": (_mod(0, resolution=0.004), ["modules[0] (id 0)", "resolution", "pixel"]),
    "resolution_string": (_mod(2, resolution=["0.01"]), ["modules[2] (id 7)", "resolution[0] must be a number", "'0.01'"]),
    "position_string": (_mod(1, position=[0, "a", 0]), ["modules[1] (id 3)", "position[1] must be a number"]),
    "position_length": (_mod(3, position=[0, 0]), ["modules[3] (id 12)", "position must be a list of 3 numbers, got 2"]),
    "position_nan": (_mod(2, position=[0, float("nan"), 0]), ["modules[2] (id 7)", "position[1] must be finite, got nan"]),
    "orientation_inf": (_mod(0, orientation=[0, 0, float("inf")]), ["modules[0] (id 0)", "orientation[2] must be finite"]),
    "rotation_nan": (_mod(1, rotation=[[1, 0, 0], [0, float("nan"), 0], [0, 0, 1]]), ["modules[1] (id 3)", "rotation[1][1]"]),
    "rotation_shape": (_mod(1, rotation=[[1, 0, 0], [0, 1, 0]]), ["modules[1] (id 3)", "rotation must be a 3x3 matrix"]),
    "rotation_not_orthonormal": (_mod(1, rotation=[[1, 0, 0], [0, 1, 0], [0, 0, 1.001]]), ["modules[1] (id 3)", "not orthonormal"]),
    "rotation_det_minus_one": (_mod(1, rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), ["modules[1] (id 3)", "determinant +1"]),
    "both_orientation_rotation": (_mod(1, orientation=[0, 0, 0]), ["modules[1] (id 3)", "either 'orientation' or 'rotation'"]),
    "neither_orientation_rotation": (_mod(0, orientation=_DEL), ["modules[0] (id 0)", "'orientation' or 'rotation'"]),
    "missing_id": (_mod(2, id=_DEL), ["modules[2]: missing required key 'id'"]),
    "id_float": (_mod(2, id=1.5), ["modules[2]: id must be an integer, got float 1.5"]),
    "id_bool": (_mod(2, id=True), ["modules[2]: id must be an integer"]),
    "id_int32": (_mod(2, id=2**31), ["modules[2]", "int32"]),
    "missing_position": (_mod(3, position=_DEL), ["modules[3] (id 12): missing required key 'position'"]),
    "missing_measurement": (_mod(3, measurement=_DEL), ["modules[3] (id 12): missing required key 'measurement'"]),
    "missing_resolution": (_mod(3, resolution=_DEL), ["modules[3] (id 12): missing required key 'resolution'"]),
    "unknown_measurement": (_mod(3, measurement="pixels"), ["modules[3] (id 12)", "'pixels'", "pixel, strip, radial, azimuthal"]),
    "x_over_x0_negative": (_mod(0, x_over_x0=-0.1), ["modules[0] (id 0): x_over_x0 must be >= 0, got -0.1"]),
    "x_over_x0_nan": (_mod(0, x_over_x0=float("nan")), ["modules[0] (id 0): x_over_x0 must be finite"]),
    "x_over_x0_inf": (_mod(0, x_over_x0=float("inf")), ["modules[0] (id 0): x_over_x0 must be finite"]),
    "module_name_not_string": (_mod(0, name=5), ["modules[0] (id 0): name must be a string"]),
    "bounds_lo_hi": (_mod(0, bounds={"u": [10, -10]}), ["modules[0] (id 0)", "bounds.u", "lo < hi"]),
    "bounds_r_negative": (_mod(2, bounds={"r": [-1, 10]}), ["modules[2] (id 7)", "bounds.r", ">= 0"]),
    "bounds_mixed": (_mod(2, bounds={"u": [-1, 1], "r": [0, 10]}), ["modules[2] (id 7)", "bounds mixes"]),
    "bounds_unknown_keys": (_mod(2, bounds={"x": [-1, 1]}), ["modules[2] (id 7)", "none of the keys u, v, r, phi"]),
    "bounds_not_mapping": (_mod(2, bounds=[0, 1]), ["modules[2] (id 7)", "bounds must be a mapping"]),
    "bounds_nan": (_mod(2, bounds={"phi": [float("nan"), 1]}), ["modules[2] (id 7)", "bounds.phi[0] must be finite"]),
    "bounds_length": (_mod(0, bounds={"u": [1, 2, 3]}), ["modules[0] (id 0)", "bounds.u must be a list of 2 numbers"]),
    "module_not_mapping": (_set(["modules", 1], [1, 2]), ["modules[1]: must be a mapping"]),
    "duplicate_module_id": (_mod(3, id=3), ["modules[3] (id 3): duplicate module id, also modules[1]"]),
    "empty_modules": (_set(["modules"], []), ["modules", "empty"]),
    "missing_modules": (_set(["modules"], _DEL), ["missing required key 'modules'"]),
    "modules_not_list": (_set(["modules"], {"id": 0}), ["modules: must be a list"]),
    "unknown_field_type": (_set(["field", "type"], "solenoid"), ["field", "'solenoid'", "none, constant"]),
    "field_missing_type": (_set(["field", "type"], _DEL), ["field: missing required key 'type'"]),
    "field_missing_B": (_set(["field", "B"], _DEL), ["field: missing required key 'B'"]),
    "field_B_length": (_set(["field", "B"], [0, 1]), ["field: B must be a list of 3 numbers"]),
    "field_B_nan": (_set(["field", "B"], [0, float("nan"), 1]), ["field: B[1] must be finite"]),
    "field_not_mapping": (_set(["field"], "none"), ["field: must be a mapping"]),
    "scatterer_missing_x0": (_set(["scatterers", 1, "x_over_x0"], _DEL), ["scatterers[1]: missing required key 'x_over_x0'"]),
    "scatterer_negative_x0": (_set(["scatterers", 0, "x_over_x0"], -1), ["scatterers[0]: x_over_x0 must be >= 0"]),
    "scatterer_no_rotation": (_set(["scatterers", 0, "orientation"], _DEL), ["scatterers[0]", "'orientation' or 'rotation'"]),
    "scatterer_bad_bounds": (_set(["scatterers", 1, "bounds"], {"r": [5, 1]}), ["scatterers[1]", "bounds.r"]),
    "duplicate_alignable": (_set(["alignables", 2, "name"], "mod00"), ["alignables[2] (name 'mod00'): duplicate alignable name, also alignables[0]"]),
    "alignable_unknown_module": (_set(["alignables", 1, "modules"], [7, 99]), ["alignables[1] (name 'downstream')", "unknown module id 99"]),
    "alignable_no_modules": (_set(["alignables", 1, "modules"], []), ["alignables[1] (name 'downstream')", "non-empty list"]),
    "alignable_missing_modules": (_set(["alignables", 2, "modules"], _DEL), ["alignables[2] (name 'only12'): missing required key 'modules'"]),
    "alignable_module_twice": (_set(["alignables", 1, "modules"], [7, 7]), ["alignables[1] (name 'downstream')", "listed twice"]),
    "alignable_missing_name": (_set(["alignables", 1, "name"], _DEL), ["alignables[1]: missing required key 'name'"]),
    "unknown_dof": (_set(["alignables", 1, "dofs"], ["Tx", "Tw"]), ["alignables[1] (name 'downstream')", "unknown dof 'Tw'", "Tx, Ty, Tz, Rx, Ry, Rz"]),
    "duplicate_dof": (_set(["alignables", 1, "dofs"], ["Tx", "Tx"]), ["alignables[1] (name 'downstream')", "Tx listed twice"]),
    "unknown_frame": (_set(["alignables", 0, "frame"], "world"), ["alignables[0] (name 'mod00')", "unknown frame 'world'", "local, global"]),
    "empty_alignables": (_set(["alignables"], []), ["alignables", "empty"]),
    "fix_unknown": (_set(["constraints", "fix"], ["mod00", "mod07"]), ["constraints.fix[1]", "unknown alignable 'mod07'"]),
    "fix_not_list": (_set(["constraints", "fix"], "mod00"), ["constraints.fix", "must be a list"]),
    "constraints_not_mapping": (_set(["constraints"], ["mod00"]), ["constraints: must be a mapping"]),
    "name_not_string": (_set(["name"], ["a"]), ["geom.", ": name must be a string, got list"]),
}  # fmt: skip


@pytest.mark.parametrize("ext", ["yaml", "json"])
@pytest.mark.parametrize("case", sorted(GEOMETRY_ERRORS))
def test_geometry_errors(tmp_path, case, ext):
    mutate, expected = GEOMETRY_ERRORS[case]
    doc = copy.deepcopy(full_geometry_doc())
    mutate(doc)
    path = write_doc(tmp_path / f"geom.{ext}", doc)
    with pytest.raises(InputError) as e:
        read_geometry(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    for s in expected:
        assert s in msg, (s, msg)


def test_default_alignable_name_collision(tmp_path):
    doc = full_geometry_doc()
    del doc["alignables"], doc["constraints"]
    doc["modules"][1]["name"] = "mod00"
    path = write_doc(tmp_path / "g.yaml", doc)
    with pytest.raises(InputError, match=r"modules\[1\] \(id 3\): default alignable name 'mod00'.*modules\[0\]"):
        read_geometry(path)


@pytest.mark.parametrize(
    "name, text, expected",
    [
        ("g.yaml", "modules:\n  - id: 0\n   position: [0, 0]\n", "malformed YAML at line 3, column"),
        ("g.yaml", "modules: [\n", "malformed YAML at line 2"),
        ("g.json", '{"modules": [\n  {"id": 0,}\n]}', "malformed JSON at line 2, column"),
        ("g.json", '{"modules": [], "modules": []}', "duplicate key 'modules'"),
        ("g.yaml", "modules: []\nname: a\nmodules: []\n", "duplicate key 'modules'"),
        ("g.yaml", "- 1\n- 2\n", "top level must be a mapping"),
        ("g.json", "[1, 2]", "top level must be a mapping"),
        ("g.yaml", "# nothing\n", "empty document"),
        ("g.yaml", "name: x\n", "missing required key 'modules'"),
    ],
)
def test_geometry_parse_errors(tmp_path, name, text, expected):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(InputError) as e:
        read_geometry(p)
    assert str(e.value).startswith(f"{p}: ") and expected in str(e.value), str(e.value)


def test_geometry_yaml_rust_reader_is_the_full_loader(tmp_path):
    """A large geometry read by the extension's YAML reader (io._rust_yaml) is the full loader's
    document, and read_geometry gives the same geometry as from JSON."""
    from kfalign import io as kio
    from kfalign import simulate as S

    g = S.telescope(n_planes=2000, spacing=1.0)
    py, pj = tmp_path / "g.yaml", tmp_path / "g.json"
    write_geometry(g, py)
    write_geometry(g, pj)
    text = py.read_text()
    doc = kio._rust_yaml(text)  # raises where it would leave the text to the slower readers
    assert repr(doc) == repr(yaml.load(text, Loader=kio._Loader))
    assert len(doc["modules"]) == 2000
    assert geometry_to_dict(read_geometry(py)) == geometry_to_dict(read_geometry(pj))


@pytest.mark.parametrize(
    "text, expected",
    [
        ("a: &x 1\nb: *x\nmodules: []\n", None),  # anchors: the full loader's value
        ("base: &b {x: 1}\nc:\n  <<: *b\nmodules: []\n", None),  # merge key
        ("modules: []\nname: a\nmodules: []\n", "malformed YAML at line 3, column 1: while constructing a mapping; found duplicate key 'modules'"),
        ("modules: []\n1: a\n1.0: b\n", "malformed YAML at line 3, column 1: while constructing a mapping; found duplicate key 1.0"),
        ("modules: []\n: a\n", "malformed YAML at line 2, column 1"),  # an empty key: yaml-rust2 takes it, libyaml not
        ("modules: [\n", "malformed YAML at line 2"),
        ("modules: []\n---\nname: x\n", "malformed YAML at line 2, column 1"),  # two documents
    ],
)
def test_geometry_yaml_rust_reader_defers(tmp_path, text, expected):
    """What the extension's YAML reader does not take plain goes to the full loader: its value, or
    its error with line and column."""
    from kfalign import io as kio

    with pytest.raises((kio._NotPlain, ValueError)):
        kio._rust_yaml(text)
    p = tmp_path / "g.yaml"
    p.write_text(text)
    if expected is None:
        assert kio._parse_yaml(str(p), text) == yaml.load(text, Loader=kio._Loader)
        return
    with pytest.raises(InputError) as e:
        read_geometry(p)
    assert expected in str(e.value), str(e.value)


def test_geometry_json_nan_token(tmp_path):
    doc = json.dumps(full_geometry_doc()).replace("0.0032", "NaN")
    p = tmp_path / "g.json"
    p.write_text(doc)
    with pytest.raises(InputError, match=r"g\.json: modules\[0\] \(id 0\): x_over_x0 must be finite, got nan"):
        read_geometry(p)


def test_geometry_file_missing_or_unreadable(tmp_path):
    with pytest.raises(InputError, match=r"nope\.yaml: file not found"):
        read_geometry(tmp_path / "nope.yaml")
    with pytest.raises(InputError, match="is a directory"):
        read_geometry(tmp_path)
    p = tmp_path / "bin.yaml"
    p.write_bytes(b"name: \xff\xfe\n")
    with pytest.raises(InputError, match=r"bin\.yaml: not UTF-8"):
        read_geometry(p)


# ---------------------------------------------------------------------------
# hits


def small_geometry(tmp_path) -> Geometry:
    doc = {"modules": [
        {"id": 0, "position": [0, 0, 0], "orientation": [0, 0, 0], "measurement": "pixel", "resolution": [1e-3, 1e-3]},
        {"id": 1, "position": [0, 0, 10], "orientation": [0, 0, 0], "measurement": "strip", "resolution": [1e-3]},
        {"id": 5, "position": [0, 0, 20], "orientation": [0, 0, 0], "measurement": "pixel", "resolution": [1e-3, 1e-3]},
        {"id": 9, "position": [0, 0, 30], "orientation": [0, 0, 0], "measurement": "azimuthal", "resolution": [1e-3]},
    ]}  # fmt: skip
    return read_geometry(write_doc(tmp_path / "small.yaml", doc))


def make_hits(n=20, optional=True, seed=0) -> Hits:
    rng = np.random.default_rng(seed)
    ids = np.array([0, 1, 5, 9], np.int32)
    module = ids[np.arange(n) % 4]
    v = rng.normal(size=n)
    v[(module == 1) | (module == 9)] = np.nan
    kw = {}
    if optional:
        kw = dict(
            sigma_u=np.where(np.arange(n) % 3 == 0, np.nan, 0.002),
            sigma_v=np.full(n, 0.003),
            p=np.full(n, 4.5),
            q=np.where(np.arange(n) % 2 == 0, -1, 1).astype(np.int8),
            vertex=np.arange(n) // 8,
        )
    return Hits(event=np.arange(n) // 8, track=(np.arange(n) // 4) % 2, module=module,
                u=rng.normal(size=n), v=v, **kw)  # fmt: skip


def assert_hits_equal(a: Hits, b: Hits):
    assert len(a) == len(b)
    for c in Hits.COLUMNS:
        x, y = getattr(a, c), getattr(b, c)
        assert x.dtype == y.dtype, c
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), c


@pytest.mark.parametrize("optional", [True, False])
def test_hits_round_trip(tmp_path, optional):
    h = make_hits(optional=optional)
    path = tmp_path / "hits.parquet"
    write_hits(h, path)
    h2 = read_hits(path)
    assert_hits_equal(h, h2)
    assert h2.source == str(path)
    schema = pq.read_schema(path)
    expect = {"event": pa.int64(), "track": pa.int64(), "module": pa.int32(), "u": pa.float64(), "v": pa.float64()}
    if optional:
        expect.update(sigma_u=pa.float64(), sigma_v=pa.float64(), p=pa.float64(), q=pa.int8(), vertex=pa.int64())
    assert {f.name: f.type for f in schema} == expect
    assert read_hits(path, small_geometry(tmp_path), strict=True) is not None
    assert check_hits(h2, small_geometry(tmp_path)) == []


def test_hits_defaults_and_empty(tmp_path):
    h = make_hits(optional=False)
    assert np.isnan(h.sigma_u).all() and (h.q == 0).all() and (h.vertex == -1).all()
    e = Hits(event=[], track=[], module=[], u=[], v=[])
    write_hits(e, tmp_path / "e.parquet")
    e2 = read_hits(tmp_path / "e.parquet", small_geometry(tmp_path), strict=True)
    assert len(e2) == 0 and e2.module.dtype == np.int32 and e2.vertex.dtype == np.int64
    # a zero-row table written by someone else, with all contract columns
    t = pa.table({"event": pa.array([], pa.int64()), "track": pa.array([], pa.int64()), "module": pa.array([], pa.int32()),
                  "u": pa.array([], pa.float64()), "v": pa.array([], pa.float64()), "q": pa.array([], pa.int8())})  # fmt: skip
    pq.write_table(t, tmp_path / "e2.parquet")
    assert len(read_hits(tmp_path / "e2.parquet")) == 0


def test_hits_other_types_accepted(tmp_path):
    """float32 and integer float columns, narrower or unsigned integer columns, extra columns, nulls."""
    t = pa.table({
        "extra": pa.array(["a", "b", "c"]),
        "event": pa.array([0, 0, 1], pa.int32()),
        "track": pa.array([1, 1, 2], pa.uint16()),
        "module": pa.array([0, 5, 1], pa.int64()),
        "u": pa.array([0.5, -1.25, 3.0], pa.float32()),
        "v": pa.array([1, 2, None], pa.int32()),
        "sigma_u": pa.array([0.001, None, 0.002], pa.float32()),
        "sigma_v": pa.array([None, None, None], pa.null()),
        "p": pa.array([5, 5, 7], pa.uint8()),
        "q": pa.array([1, None, -1], pa.int64()),
        "vertex": pa.array([0, None, 3], pa.int16()),
        "junk": pa.array([[1], [2], [3]]),
    })  # fmt: skip
    path = tmp_path / "h.parquet"
    pq.write_table(t, path)
    h = read_hits(path)
    assert h.event.dtype == np.int64 and h.module.dtype == np.int32 and h.q.dtype == np.int8
    assert h.u.dtype == np.float64 and h.u.tolist() == [0.5, -1.25, 3.0]
    assert h.v[:2].tolist() == [1.0, 2.0] and np.isnan(h.v[2])
    assert h.sigma_u[0] == np.float64(np.float32(0.001)) and np.isnan(h.sigma_u[1])
    assert np.isnan(h.sigma_v).all()
    assert h.p.tolist() == [5.0, 5.0, 7.0]
    assert h.q.tolist() == [1, 0, -1] and h.vertex.tolist() == [0, -1, 3]
    assert check_hits(h, small_geometry(tmp_path)) == []


def _write_table(path, **cols):
    base = {"event": pa.array([0, 0, 1], pa.int64()), "track": pa.array([0, 0, 0], pa.int64()),
            "module": pa.array([0, 1, 5], pa.int32()), "u": pa.array([0.1, 0.2, 0.3]), "v": pa.array([0.1, None, 0.3])}  # fmt: skip
    for k, v in cols.items():
        if v is None:
            del base[k]
        else:
            base[k] = v
    pq.write_table(pa.table(base), path)
    return path


@pytest.mark.parametrize(
    "cols, expected",
    [
        (dict(u=None, v=None), ["missing required columns 'u', 'v'", "columns present: event, track, module"]),
        (dict(event=None), ["missing required column 'event'", "columns present: track, module, u, v"]),
        (dict(module=pa.array(["0", "1", "5"])), ["column 'module'", "integer type", "int32", "found string"]),
        (dict(event=pa.array([0.0, 0.0, 1.0])), ["column 'event'", "integer type", "int64", "found double"]),
        (dict(u=pa.array(["a", "b", "c"])), ["column 'u'", "floating-point", "found string"]),
        (dict(q=pa.array([True, False, True])), ["column 'q'", "integer type", "int8", "found bool"]),
        (dict(sigma_u=pa.array([[1.0], [2.0], [3.0]])), ["column 'sigma_u'", "found list<"]),
        (dict(module=pa.array([0, 2**31, 5], pa.int64())), ["column 'module'", "value 2147483648 at row 1", "int32"]),
        (dict(event=pa.array([0, 2**63, 1], pa.uint64())), ["column 'event'", "at row 1", "int64"]),
        (dict(q=pa.array([1, -1, 300], pa.int32())), ["column 'q'", "value 300 at row 2", "int8"]),
        (dict(track=pa.array([0, None, 0], pa.int64())), ["column 'track'", "null at row 1"]),
        (dict(module=pa.array([None, None, None], pa.null())), ["column 'module'", "integer type", "found null"]),
    ],
)
def test_hits_read_errors(tmp_path, cols, expected):
    path = _write_table(tmp_path / "bad.parquet", **cols)
    with pytest.raises(InputError) as e:
        read_hits(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    for s in expected:
        assert s in msg, (s, msg)


def test_hits_not_parquet(tmp_path):
    p = tmp_path / "hits.parquet"
    p.write_text("event,track,module,u,v\n0,0,0,0.1,0.2\n")
    with pytest.raises(InputError, match=r"hits\.parquet: not a readable Parquet file"):
        read_hits(p)
    with pytest.raises(InputError, match=r"missing\.parquet: file not found"):
        read_hits(tmp_path / "missing.parquet")
    with pytest.raises(InputError, match="directory"):
        read_hits(tmp_path)


def test_check_hits_reasons(tmp_path):
    geo = small_geometry(tmp_path)
    n = 24
    h = make_hits(n)
    h.event[:] = 3
    # one measurement per module and track (a repeated (event, track, module) is itself a problem)
    h.track[:] = 1 + 10 * (np.arange(n) // 4)
    h.track[17] = 1
    h.module[17], h.v[17] = 5, 0.1
    h.sigma_u[17] = -0.002
    h.module[2] = 42  # unknown module
    h.u[3] = np.inf
    h.module[4], h.v[4] = 0, np.nan  # pixel without v
    h.module[5], h.v[5] = 1, 0.7  # strip with a v: allowed (ignored)
    h.sigma_v[6] = 0.0
    h.sigma_u[7] = np.inf
    h.p[8] = -1.0
    h.p[9] = np.inf
    h.q[10] = 2
    h.vertex[11] = -2
    h.sigma_u[12] = np.nan  # absent: fine
    probs = check_hits(h, geo)
    rows = [r for r, _ in probs]
    assert rows == sorted(rows) == [2, 3, 4, 6, 7, 8, 9, 10, 11, 17]
    msgs = dict(probs)
    assert msgs[17] == "row 17 (event 3, track 1, module 5): sigma_u must be > 0, got -0.002"
    assert msgs[2] == "row 2 (event 3, track 1, module 42): module 42 is not in the geometry"
    assert msgs[3].endswith("u must be finite, got inf")
    assert msgs[4].endswith("v must be finite for a pixel module, got nan")
    assert msgs[6].endswith("sigma_v must be > 0, got 0.0")
    assert msgs[7].endswith("sigma_u must be finite, got inf")
    assert msgs[8].endswith("p must be > 0, got -1.0")
    assert msgs[9].endswith("p must be finite, got inf")
    assert msgs[10].endswith("q must be -1, 0 or 1, got 2")
    assert msgs[11].endswith("vertex must be >= 0 or -1 (none), got -2")
    assert np.flatnonzero(bad_hits_mask(h, geo)).tolist() == sorted(set(rows))
    # without a geometry the module checks are skipped
    assert [r for r, _ in check_hits(h, None)] == [3, 6, 7, 8, 9, 10, 11, 17]
    assert len(check_hits(h, geo, limit=3)) == 3
    # one row with two problems gives two entries
    h.p[17] = 0.0
    assert [r for r, _ in check_hits(h, geo)].count(17) == 2


def test_read_hits_strict(tmp_path):
    geo = small_geometry(tmp_path)
    h = make_hits(24)
    h.sigma_u[17] = -0.002
    h.q[20] = 5
    h.p[20] = 0
    path = tmp_path / "hits.parquet"
    write_hits(h, path)
    read_hits(path, geo)  # not strict: no value checks
    with pytest.raises(InputError) as e:
        read_hits(path, geo, strict=True)
    assert str(e.value) == (
        f"{path}: row 17 (event 2, track 0, module 1): sigma_u must be > 0, got -0.002 (and 1 more bad row)"
    )
    h.sigma_u[17] = 0.002
    h.q[20] = 0
    h.p[20] = 1.0
    h.module[3] = 77
    write_hits(h, path)
    read_hits(path, strict=True)  # without geometry the unknown module is not seen
    with pytest.raises(InputError, match=r"row 3 \(event 0, track 0, module 77\): module 77 is not in the geometry$"):
        read_hits(path, geo, strict=True)


def test_check_hits_vectorised_large(tmp_path):
    geo = small_geometry(tmp_path)
    n = 400_000
    h = make_hits(n, seed=3)
    h.u[[12345, 300001]] = np.nan
    h.q[99999] = 7
    assert [r for r, _ in check_hits(h, geo)] == [12345, 99999, 300001]


# ---------------------------------------------------------------------------
# alignment constants


def sample_constants():
    al = {
        "mod03": {"delta": {"Tx": 0.0123, "Ty": -0.004, "Tz": 0.0, "Rx": 0.0, "Ry": 0.0, "Rz": 0.0002},
                  "error": {"Tx": 0.0011, "Ty": 0.0012, "Tz": 0.0, "Rx": 0.0, "Ry": 0.0, "Rz": 0.00003}},
        "plane.a": {"delta": {"Tx": 1 / 3, "Ty": 0.0, "Tz": 0.0, "Rx": 0.0, "Ry": 0.0, "Rz": -1e-17},
                    "error": {"Tx": 0.1, "Ty": 0.0, "Tz": 0.0, "Rx": 0.0, "Ry": 0.0, "Rz": 0.2}},
    }  # fmt: skip
    params = ["mod03.Tx", "mod03.Ty", "mod03.Rz", "plane.a.Tx", "plane.a.Rz"]
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 5))
    cov = a @ a.T * 1e-6
    return al, params, cov


def test_constants_round_trip(tmp_path):
    al, params, cov = sample_constants()
    path = tmp_path / "c.json"
    write_constants(path, al, params, cov)
    c = read_constants(path)
    assert c["alignables"] == al
    assert c["parameters"] == params
    assert c["covariance"].dtype == np.float64 and np.array_equal(c["covariance"], cov)
    doc = json.loads(path.read_text())
    assert doc["format"] == "alignment-constants/1"
    # write back what was read: identical file
    write_constants(tmp_path / "d.json", c["alignables"], c["parameters"], c["covariance"])
    assert (tmp_path / "d.json").read_text() == path.read_text()
    assert sorted(os.listdir(tmp_path)) == ["c.json", "d.json"]  # no temporaries left


def test_constants_misalignment_only(tmp_path):
    """error may be omitted; missing dofs read as 0; deltas may be given as 6 numbers."""
    path = tmp_path / "mis.json"
    path.write_text(json.dumps({"format": "alignment-constants/1", "alignables": {"mod01": {"delta": {"Ty": 0.05}}}}))
    c = read_constants(path)
    assert c["alignables"]["mod01"]["delta"] == {"Tx": 0.0, "Ty": 0.05, "Tz": 0.0, "Rx": 0.0, "Ry": 0.0, "Rz": 0.0}
    assert c["alignables"]["mod01"]["error"] is None
    assert c["parameters"] == [] and c["covariance"] is None
    write_constants(path, {"m": {"delta": np.arange(6) * 0.1}, "n": {"delta": {"Rz": 1e-3}, "error": {"Rz": 1e-4}}})
    c = read_constants(path)
    assert list(c["alignables"]["m"]["delta"].values()) == [0.0, 0.1, 0.2, 0.30000000000000004, 0.4, 0.5]
    assert c["alignables"]["m"]["error"] is None
    assert c["alignables"]["n"]["error"]["Rz"] == 1e-4 and c["alignables"]["n"]["error"]["Tx"] == 0.0
    assert "error" not in json.loads(path.read_text())["alignables"]["m"]


def _constants_doc():
    al, params, cov = sample_constants()
    return {"format": "alignment-constants/1", "alignables": al, "parameters": params, "covariance": cov.tolist()}


CONSTANTS_ERRORS = {
    "missing_format": (_set(["format"], _DEL), ["missing required key 'format'", "alignment-constants/1"]),
    "wrong_format": (_set(["format"], "alignment-constants/2"), ["format: unsupported format 'alignment-constants/2'"]),
    "missing_alignables": (_set(["alignables"], _DEL), ["missing required key 'alignables'"]),
    "missing_delta": (_set(["alignables", "mod03", "delta"], _DEL), ["alignables.mod03: missing required key 'delta'"]),
    "unknown_dof": (_set(["alignables", "mod03", "delta", "Tw"], 1.0), ["alignables.mod03.delta: unknown dof 'Tw'"]),
    "unknown_dof_error": (_set(["alignables", "mod03", "error", "tx"], 1.0), ["alignables.mod03.error: unknown dof 'tx'"]),
    "delta_nan": (_set(["alignables", "plane.a", "delta", "Ty"], float("nan")), ["alignables.plane.a.delta.Ty: must be finite, got nan"]),
    "delta_string": (_set(["alignables", "mod03", "delta", "Tx"], "0.1"), ["alignables.mod03.delta.Tx: must be a number"]),
    "error_negative": (_set(["alignables", "mod03", "error", "Tx"], -0.1), ["alignables.mod03.error.Tx", ">= 0"]),
    "param_unknown_dof": (_set(["parameters", 1], "mod03.Tq"), ["parameters[1]: unknown dof 'Tq'"]),
    "param_unknown_alignable": (_set(["parameters", 0], "mod99.Tx"), ["parameters[0]: unknown alignable 'mod99'"]),
    "param_duplicate": (_set(["parameters", 1], "mod03.Tx"), ["parameters[1]", "listed twice"]),
    "cov_rows": (lambda d: d["covariance"].pop(), ["covariance: must be a 5x5 matrix", "got 4 rows"]),
    "cov_cols": (lambda d: d["covariance"][2].pop(), ["covariance[2]: must be a row of 5 numbers", "got 4"]),
    "cov_nan": (_set(["covariance", 1, 2], float("inf")), ["covariance[1][2]: must be finite, got inf"]),
    "cov_asymmetric": (_set(["covariance", 1, 2], 1.0), ["covariance: is not symmetric", "[1][2]", "mod03.Ty / mod03.Rz"]),
    "cov_negative_variance": (lambda d: d["covariance"][0].__setitem__(0, -1.0), ["covariance[0][0]", "variance of mod03.Tx"]),
    "cov_without_parameters": (_set(["parameters"], _DEL), ["covariance: is given but 'parameters'"]),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CONSTANTS_ERRORS))
def test_constants_errors(tmp_path, case):
    mutate, expected = CONSTANTS_ERRORS[case]
    doc = _constants_doc()
    mutate(doc)
    path = tmp_path / "consts.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        read_constants(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: "), msg
    for s in expected:
        assert s in msg, (s, msg)


def test_constants_file_errors(tmp_path):
    with pytest.raises(InputError, match=r"none\.json: file not found"):
        read_constants(tmp_path / "none.json")
    p = tmp_path / "bad.json"
    p.write_text('{"format": "alignment-constants/1",\n "alignables": {,}}')
    with pytest.raises(InputError, match=r"bad\.json: malformed JSON at line 2, column"):
        read_constants(p)
    p.write_text("[]")
    with pytest.raises(InputError, match="top level must be a mapping"):
        read_constants(p)


def test_write_constants_validates_and_is_atomic(tmp_path):
    al, params, cov = sample_constants()
    path = tmp_path / "c.json"
    write_constants(path, al, params, cov)
    before = path.read_text()
    with pytest.raises(InputError, match=r"c\.json: alignables\.mod03\.delta: unknown dof 'Tw'"):
        write_constants(path, {"mod03": {"delta": {"Tw": 1.0}}})
    with pytest.raises(InputError, match="not symmetric"):
        bad = cov.copy()
        bad[0, 1] += 1
        write_constants(path, al, params, bad)
    assert path.read_text() == before  # the old file is untouched
    assert os.listdir(tmp_path) == ["c.json"]
    with pytest.raises(InputError, match="cannot write"):
        write_constants(tmp_path / "no" / "such" / "dir.json", al)


@pytest.mark.parametrize("suffix,text", [
    (".yaml", "name: x\nmodules: " + "9" * 5000 + "\n"),
    (".json", '{"name": "x", "modules": ' + "9" * 5000 + "}"),
    (".yaml", "a: " + "[" * 3000 + "]" * 3000 + "\n"),
    (".json", '{"a": ' + "[" * 3000 + "]" * 3000 + "}"),
])
def test_unreadable_values_are_input_errors(tmp_path, suffix, text):
    """An integer beyond Python's 4300-digit conversion limit, or nesting beyond the
    recursion limit, is an InputError naming the file, not a bare ValueError."""
    p = tmp_path / f"g{suffix}"
    p.write_text(text)
    with pytest.raises(InputError, match=str(p.name)):
        read_geometry(p)
