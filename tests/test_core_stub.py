"""The extension's type stub (_core.pyi) names exactly what the extension has."""
import ast
import inspect
from pathlib import Path

from kfalign import _core

STUB = Path(_core.__file__).with_name("_core.pyi")


def _stub_names():
    tree = ast.parse(STUB.read_text())
    top, members = set(), {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            top.add(node.name)
            members[node.name] = {n.name for n in node.body if isinstance(n, ast.FunctionDef)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            top.add(node.target.id)
        elif isinstance(node, ast.FunctionDef):
            top.add(node.name)
    return top, members


def test_stub_lists_every_public_name_of_the_extension():
    top, members = _stub_names()
    public = {n for n in dir(_core) if not n.startswith("_")}
    assert public == top
    for cls, names in members.items():
        have = {n for n, _ in inspect.getmembers(getattr(_core, cls)) if not n.startswith("_")}
        assert have == names - {"__init__", "__len__"}, cls


def test_names_come_from_the_core():
    from kfalign import geometry
    from kfalign.align import TRACK_STATUS, VERTEX_STATUS

    assert list(geometry.DOFS) == _core.DOF_NAMES and _core.NDOF == len(geometry.DOFS)
    assert list(geometry.MEASUREMENTS) == _core.MEASUREMENT_KINDS
    assert [geometry.MEAS_DIM[m] for m in geometry.MEASUREMENTS] == _core.MEASUREMENT_DIMS
    assert TRACK_STATUS == _core.TRACK_OUTCOMES and VERTEX_STATUS == _core.VERTEX_OUTCOMES
