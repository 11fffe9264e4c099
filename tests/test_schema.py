"""The TOML reference (docs/toml.md) and the reader cannot drift apart: the page is
generated from the reader's table of keys, every key the reader reads is declared
there, and every declared key is read."""

import ast
import re
from pathlib import Path

import pytest

import rheojax as rj
from rheojax.io import _keys as keys
from rheojax.io import _schema as schema

ROOT = Path(__file__).resolve().parents[1]


def _literal_keys() -> set[str]:
    """String keys passed to the reader's get()/floats() calls in rheojax/io/_schema.py."""
    tree = ast.parse(Path(schema.__file__).read_text())
    out = set()
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr in ("get", "floats")
            and ast.unparse(node.func.value) not in ("doc", "pr.t")  # the raw TOML dicts
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.add(node.args[0].value)
    return out


def test_reference_page_is_generated_from_the_reader():
    page = (ROOT / "docs" / "toml.md").read_text()
    assert page == keys.toml_reference(), "docs/toml.md is stale: regenerate it with rheojax.io.toml_reference()"


def test_every_declared_key_is_read_and_every_read_key_is_declared():
    read = _literal_keys()
    declared = {k for table in keys.KEYS.values() for k in table if "<" not in k}
    # material keys are read by name from the table and checked by Material.from_dict
    dynamic = set(keys.KEYS["material"]) - {"preset"}
    assert read - declared == set(), f"read but not documented: {sorted(read - declared)}"
    assert declared - read - dynamic == set(), f"documented but never read: {sorted(declared - read - dynamic)}"


def test_material_keys_are_what_material_accepts():
    for n in (1, 2, 3):
        m = rj.Material(0.3, [1e4] * n, [1e6] * n, [1e5] * n, 10.0)
        for k in m.to_dict():
            assert keys.declared_key("material", k), k
    assert not keys.declared_key("material", "E0") and not keys.declared_key("material", "beta1")


def test_reading_an_undeclared_key_is_caught():
    sec = schema._Section("body", {"colour": "red"}, "f.toml: ")
    with pytest.raises(AssertionError, match=re.escape("[body] colour")):
        sec.get("colour", str)


@pytest.mark.parametrize("path", sorted((ROOT / "examples").glob("*.toml")), ids=lambda p: p.name)
def test_every_example_reads_only_declared_keys(path):
    doc = schema.read_toml(path, "scenario")
    for section, table in doc.items():
        tables = table if isinstance(table, list) else [table]
        for t in tables:
            for key in t:
                assert keys.declared_key(section, key), f"{path.name}: [{section}] {key}"
