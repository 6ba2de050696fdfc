"""The typed schema of the contract's files (kfalign.schema_files) and the readers built on it."""
import gc
import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))

from kfalign import schema_files as S  # noqa: E402
from kfalign.errors import InputError  # noqa: E402
from kfalign.geometry import rotation_from_orientation  # noqa: E402
from kfalign.io import Hits, _no_gc, _rotation_stack, check_hits, read_constants, read_geometry  # noqa: E402

MOD = "{id: %s, position: [0, 0, 0], orientation: [0, 0, 0], measurement: pixel, resolution: [0.01, 0.01]%s}"


def _geom(tmp_path, text, name="g.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_models_declare_types_and_ranges():
    s = S.ModuleSchema.model_json_schema()
    props = s["properties"]
    assert props["id"]["minimum"] == -(2**31) and props["id"]["maximum"] == 2**31 - 1
    assert props["resolution"]["items"]["exclusiveMinimum"] == 0
    assert props["position"]["minItems"] == props["position"]["maxItems"] == 3
    assert set(s["required"]) == {"id", "position", "measurement", "resolution"}
    assert props["measurement"]["enum"] == ["pixel", "strip", "radial", "azimuthal"]
    e = S.ErrorSchema.model_json_schema()["properties"]["Tx"]["anyOf"][0]
    assert e["minimum"] == 0


def test_hit_columns_are_the_contract_columns():
    assert tuple(S.HIT_COLUMNS) == Hits.COLUMNS
    assert [c.name for c in S.HIT_COLUMNS.values() if c.required] == ["event", "track", "module", "u", "v"]
    assert {c.name: c.dtype for c in S.HIT_COLUMNS.values()}["q"] == "int8"


def test_hit_column_ranges_drive_the_row_checks():
    n = 4
    h = Hits(event=np.arange(n), track=np.zeros(n), module=np.zeros(n, np.int32), u=np.zeros(n), v=np.zeros(n),
             sigma_u=np.array([np.nan, -1.0, 0.1, 0.1]), q=np.array([0, 1, 2, -1]), vertex=np.array([-1, 0, 3, -4]))
    msgs = dict(check_hits(h))
    assert sorted(msgs) == [1, 2, 3], msgs
    assert msgs[1].endswith("sigma_u must be > 0, got -1.0"), msgs
    assert msgs[2].endswith("q must be -1, 0 or 1, got 2"), msgs
    assert msgs[3].endswith("vertex must be >= 0 or -1 (none), got -4"), msgs


def test_rotation_stack_is_the_per_module_formula():
    o = np.random.default_rng(3).uniform(-4, 4, (500, 3))
    ref = np.array([rotation_from_orientation(*x) for x in o])
    assert np.array_equal(_rotation_stack(o), ref)  # the same floats, not merely close


def test_null_reads_as_an_absent_key(tmp_path):
    with pytest.raises(InputError, match=r"modules\[0\]: missing required key 'id'$"):
        read_geometry(_geom(tmp_path, "modules:\n  - " + MOD % ("null", "") + "\n"))
    g = read_geometry(_geom(tmp_path, "modules:\n  - " + MOD % ("0", ", x_over_x0: null, bounds: null") + "\n"))
    assert g.modules[0].x_over_x0 == 0.0 and g.modules[0].bounds is None
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"format": "alignment-constants/1", "alignables": {"a": {"delta": None}}}))
    with pytest.raises(InputError, match=r"c\.json: alignables\.a: missing required key 'delta'$"):
        read_constants(p)


def test_yaml_1_1_numbers_and_messages_with_key_paths(tmp_path):
    g = read_geometry(_geom(tmp_path, "modules:\n  - {id: 0x10, position: [1e-3, 1_000, .5], orientation: [0, 0, 0],"
                                      " measurement: strip, resolution: 5e-3}\n"))
    m = g.modules[0]
    assert m.id == 16 and m.position.tolist() == [0.001, 1000.0, 0.5] and m.resolution.tolist() == [0.005]
    with pytest.raises(InputError, match=r"modules\[1\] \(id 1\): bounds\.u must be a list of 2 numbers, got null"):
        read_geometry(_geom(tmp_path, "modules:\n  - " + MOD % ("0", "") + "\n  - " + MOD % ("1", ", bounds: {u: null}")
                            + "\n"))
    with pytest.raises(InputError, match=r"alignables\[0\] \(name 'a'\): modules\[0\] must be an integer module id, "
                                         r"got string '0'"):
        read_geometry(_geom(tmp_path, "modules:\n  - " + MOD % ("0", "") + "\nalignables: [{name: a, modules: ['0']}]\n"))
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"format": "alignment-constants/1", "alignables": {"a": {"delta": {"Tx": True}}}}))
    with pytest.raises(InputError, match=r"alignables\.a\.delta\.Tx: must be a number, got boolean True"):
        read_constants(p)


def test_modules_do_not_share_arrays_or_bounds(tmp_path):
    b = ", bounds: {u: [-1, 1], v: [-2, 2]}"
    g = read_geometry(_geom(tmp_path, "modules:\n  - " + MOD % ("0", b) + "\n  - " + MOD % ("1", b) + "\n"))
    a, c = g.modules
    a.position[0] += 5.0
    a.rotation[0, 0] = 2.0
    a.bounds["u"] = (0.0, 1.0)
    assert c.position[0] == 0.0 and c.rotation[0, 0] == 1.0 and c.bounds["u"] == (-1.0, 1.0)


@pytest.mark.parametrize("enabled", [True, False])
def test_reading_pauses_the_gc_and_restores_it(tmp_path, enabled):
    was = gc.isenabled()
    try:
        (gc.enable if enabled else gc.disable)()
        with pytest.raises(InputError):
            read_geometry(_geom(tmp_path, "modules: []\n"))
        assert gc.isenabled() is enabled
        with _no_gc():
            assert not gc.isenabled()
        assert gc.isenabled() is enabled
    finally:
        (gc.enable if was else gc.disable)()


def test_an_integer_too_large_for_a_float_is_one_line(tmp_path):
    p = tmp_path / "g.json"
    p.write_text('{"modules": [{"id": 0, "position": [1' + "0" * 400 + ', 0, 0], "orientation": [0, 0, 0], '
                 '"measurement": "pixel", "resolution": [0.1, 0.1]}]}')
    with pytest.raises(InputError, match=r"g\.json: modules\[0\] \(id 0\): position\[0\] must be a number that fits "
                                         r"a float64, got int 1000"):
        read_geometry(p)
