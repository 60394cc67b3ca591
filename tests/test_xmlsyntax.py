"""The shared Mitsuba-syntax reader (physhead_mi.xmlsyntax): tree, defaults, values, fill, errors."""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import pytest

from physhead_mi.mitsuba_scene import SceneError
from physhead_mi.xmlsyntax import Reader, field_kind, meta, parse_xml


class DocError(SceneError):
    """The caller's own error class: the reader must raise exactly this."""


Vec3 = tuple[float, float, float]


@dataclass
class Demo:
    count: int = 1
    scale: float = field(default=1.0, metadata=meta("metres", 0.0, 2.0))
    mode: str = field(default="a", metadata=meta("letter", choices=("a", "b")))
    on: bool = False
    where: Vec3 = (0.0, 0.0, 0.0)
    spread: tuple[float, float, float] = (0.0, 0.0, 0.0)
    colour: tuple = (1.0, 1.0, 1.0)


def _doc(body: str) -> str:
    return f'<scene>\n  <default name="n" value="3"/>\n  <demo type="x">\n{body}\n  </demo>\n</scene>\n'


def _read(body: str, **reader_kw):
    root = parse_xml(_doc(body), "d.xml", DocError)
    reader = Reader("d.xml", DocError, **reader_kw)
    reader.read_defaults([c for c in root.children if c.tag == "default"], {})
    return reader, root.children[1]


def _value(elem: str, kind: str, meta=None, **reader_kw):
    reader, demo = _read(elem, **reader_kw)
    return reader.value(demo.children[0], kind, meta)


def test01_tree_has_tags_attributes_and_lines():
    root = parse_xml(_doc('    <integer name="count" value="$n"/>\n    <float name="scale" value="2"/>'),
                     "d.xml", DocError)
    assert (root.tag, root.line) == ("scene", 1)
    assert [(c.tag, c.line) for c in root.children] == [("default", 2), ("demo", 3)]
    demo = root.children[1]
    assert demo.attrs == {"type": "x"}
    assert [(c.tag, c.attrs["name"], c.line) for c in demo.children] == [("integer", "count", 4), ("float", "scale", 5)]
    assert demo.children[0].attrs["value"] == "$n"  # raw: substitution happens on reading


def test02_malformed_xml_raises_the_callers_class_with_file_and_line():
    with pytest.raises(DocError, match=r"^d\.xml, line 3, column \d+: not valid XML \(malformed XML: ") as e:
        parse_xml("<scene>\n  <a>\n  </b>\n</scene>", "d.xml", DocError)
    assert type(e.value) is DocError


def test03_defaults_substitution_and_overrides():
    root = parse_xml('<s><default name="a" value="1"/><default name="a" value="2"/>'
                     '<default name="b" value="x"/></s>', "d.xml", DocError)
    last = Reader("d.xml", DocError)
    last.read_defaults(root.children, {})
    first = Reader("d.xml", DocError)
    first.read_defaults(root.children, {"b": 7})
    assert last.defines == {"a": "2", "b": "x"}
    assert first.defines == {"a": "2", "b": "7"}  # overrides win, converted to str
    first = Reader("d.xml", DocError)
    first.read_defaults(root.children, {}, first_wins=True)
    assert first.defines["a"] == "1"
    node = parse_xml('<string value="$a$b-$a.$b"/>', "d.xml", DocError)
    assert last.attr(node, "value") == "2x-2.x"
    assert last.attr(node, "missing") is None and last.attr(node, "missing", "$a") == "2"
    # identifiers only: "$1" is left as written; with the default pattern it must be defined
    ident = Reader("d.xml", DocError, {"v": 1}, name_pattern=r"[A-Za-z_]\w*")
    assert ident.attr(parse_xml('<s value="$1 $v"/>', "d.xml", DocError), "value") == "$1 1"
    with pytest.raises(DocError, match=r"\$1 is not defined"):
        Reader("d.xml", DocError, {"v": 1}).attr(parse_xml('<s value="$1"/>', "d.xml", DocError), "value")


def test04_default_needs_name_and_value():
    for bad in ('<default value="1"/>', '<default name="" value="1"/>', '<default name="a"/>'):
        root = parse_xml(f"<s>\n{bad}</s>", "d.xml", DocError)
        with pytest.raises(DocError, match=r"d\.xml, line 2, <default>: <default> needs name"):
            Reader("d.xml", DocError).read_defaults(root.children, {})


def test05_undefined_name_names_file_line_element_and_the_fix():
    reader, demo = _read('\n\n    <integer name="count" value="$nope"/>')
    with pytest.raises(DocError) as e:
        reader.fill(demo, Demo)
    assert str(e.value) == ('d.xml, line 6, <integer>: $nope is not defined (add <default name="nope" '
                            'value="..."/> or pass it as -D nope=...)')


@pytest.mark.parametrize("elem, kind, expected", [
    ('<integer name="count" value="$n"/>', "int", 3),
    ('<integer name="count" value="-12"/>', "int", -12),
    ('<float name="scale" value="1.5e-3"/>', "float", 1.5e-3),
    ('<integer name="scale" value="2"/>', "float", 2.0),  # an <integer> is a valid float
    ('<boolean name="on" value="TRUE"/>', "bool", True),
    ('<boolean name="on" value="0"/>', "bool", False),
    ('<string name="mode" value=" $n b "/>', "str", " 3 b "),
    ('<vector name="colour" value="1, 2 ,3,4"/>', "vector", (1.0, 2.0, 3.0, 4.0)),
    ('<point name="colour" value="0.25"/>', "vector", (0.25,)),
    ('<vector name="where" value="1 2 3"/>', "vec3", (1.0, 2.0, 3.0)),
    ('<point name="where" value="0.5"/>', "vec3", (0.5, 0.5, 0.5)),  # Mitsuba: one value repeats
    ('<vector name="where" x="1" z="$n"/>', "vec3", (1.0, 0.0, 3.0)),  # missing components are 0
])
def test06_each_kind(elem, kind, expected):
    out = _value(elem, kind)
    assert out == expected and type(out) is type(expected)


def test07_rgb_only_where_the_caller_allows_it():
    assert _value('<rgb name="colour" value="0.1 0.2 0.3"/>', "vector", rgb=True) == (0.1, 0.2, 0.3)
    with pytest.raises(DocError, match=r"must be given as <vector>/<point>, not <rgb>"):
        _value('<rgb name="colour" value="0.1 0.2 0.3"/>', "vector")
    with pytest.raises(DocError, match=r"must be given as <vector>/<point>/<rgb>, not <float>"):
        _value('<float name="colour" value="1"/>', "vector", rgb=True)


@pytest.mark.parametrize("elem, kind, message", [
    ('<float name="count" value="2"/>', "int", "parameter 'count' must be given as <integer>, not <float>"),
    ('<string name="scale" value="2"/>', "float", "parameter 'scale' must be given as <float>/<integer>, not <string>"),
    ('<integer name="on" value="1"/>', "bool", "parameter 'on' must be given as <boolean>, not <integer>"),
    ('<float name="mode" value="1"/>', "str", "parameter 'mode' must be given as <string>, not <float>"),
    ('<integer name="count"/>', "int", "parameter 'count' needs value=\"...\""),
    ('<integer name="count" value="2.5"/>', "int", "parameter 'count': cannot read '2.5' as an integer"),
    ('<float name="scale" value="one"/>', "float", "parameter 'scale': cannot read 'one' as a number"),
    ('<boolean name="on" value="yes"/>', "bool", "parameter 'on': cannot read 'yes' as true/false"),
    ('<float name="scale" value="nan"/>', "float", "parameter 'scale': cannot read 'nan': not a finite number"),
    ('<float name="scale" value="-inf"/>', "float", "parameter 'scale': cannot read '-inf': not a finite number"),
    ('<float name="scale" value="1e400"/>', "float", "parameter 'scale': cannot read '1e400': not a finite number"),
    ('<vector name="colour" value=""/>', "vector", "parameter 'colour': cannot read '' as a list of numbers"),
    ('<vector name="colour" value="1, x"/>', "vector", "parameter 'colour': cannot read '1, x' as a list of numbers"),
    ('<vector name="colour" value="0, nan"/>', "vector", "parameter 'colour': cannot read '0, nan': not a finite number"),
    ('<vector name="where" value="1 2"/>', "vec3", "parameter 'where': cannot read '1 2' as 3 numbers"),
    ('<vector name="where" value="1 2 3 4"/>', "vec3", "parameter 'where': cannot read '1 2 3 4' as 3 numbers"),
    ('<vector name="where" x="1,2" y=""/>', "vec3", "parameter 'where': cannot read \"x='1,2' y='' z='0'\" as 3 numbers"),
    ('<point name="where" y="inf"/>', "vec3", "parameter 'where': cannot read \"x='0' y='inf' z='0'\": not a finite number"),
])
def test08_bad_values_name_file_line_element(elem, kind, message):
    tag = re.match(r"<(\w+)", elem).group(1)
    with pytest.raises(DocError) as e:
        _value(elem, kind)
    assert str(e.value) == f"d.xml, line 4, <{tag}>: {message}"


def test09_range_and_choices_from_metadata():
    meta = {"doc": "metres", "low": 0.0, "high": 2.0}
    assert _value('<float name="scale" value="0"/>', "float", meta) == 0.0  # inclusive ends
    assert _value('<float name="scale" value="2"/>', "float", meta) == 2.0
    with pytest.raises(DocError, match=r"line 4, <float>: scale=2\.0001 is out of range \[0\.0, 2\.0\] \(metres\)"):
        _value('<float name="scale" value="2.0001"/>', "float", meta)
    with pytest.raises(DocError, match=r"count=-1 is out of range \[0, inf\]"):
        _value('<integer name="count" value="-1"/>', "int", {"low": 0})
    with pytest.raises(DocError, match=r"mode='c'; choose one of 'a', 'b'"):
        _value('<string name="mode" value="c"/>', "str", {"choices": ("a", "b")})


def test10_field_kind_and_metadata_from_the_field():
    import dataclasses

    assert meta("metres", 0.0, 2.0) == {"doc": "metres", "low": 0.0, "high": 2.0, "choices": None}
    # real type objects (no postponed annotations) map the same way as their names
    plain = dataclasses.make_dataclass("Plain", [("n", int), ("v", tuple[float, float, float]), ("t", tuple)])
    assert [field_kind(f) for f in dataclasses.fields(plain)] == ["int", "vec3", "vector"]

    kinds = {f.name: field_kind(f) for f in dataclasses.fields(Demo)}
    assert kinds == {"count": "int", "scale": "float", "mode": "str", "on": "bool", "where": "vec3",
                     "spread": "vec3", "colour": "vector"}


def test11_fill_maps_values_onto_the_dataclass():
    reader, demo = _read('    <integer name="count" value="$n"/>\n    <float name="scale" value="1.5"/>\n'
                         '    <point name="where" value="1, 2, 3"/>\n    <boolean name="on" value="true"/>')
    kw = reader.fill(demo, Demo)
    assert kw == {"count": 3, "scale": 1.5, "where": (1.0, 2.0, 3.0), "on": True}
    assert reader.build(demo, Demo, **kw) == Demo(count=3, scale=1.5, where=(1.0, 2.0, 3.0), on=True)
    reader, demo = _read('    <float name="scale" value="5"/>')
    with pytest.raises(DocError, match=r"line 4, <float>: scale=5\.0 is out of range \[0\.0, 2\.0\] \(metres\)"):
        reader.fill(demo, Demo)  # fill applies the field's metadata
    reader, demo = _read('    <string name="mode" value="z"/>')
    with pytest.raises(DocError, match=r"mode='z'; choose one of 'a', 'b'"):
        reader.fill(demo, Demo)


@pytest.mark.parametrize("body, allowed, skip, message", [
    ('<integer name="cuont" value="1"/>', None, (),
     "line 4, <integer>: unknown parameter 'cuont' of <demo type='x'>; allowed: colour, count, mode, on, scale, spread, where"),
    ('<float name="on" value="1"/>', ("count", "scale"), (),
     "line 4, <float>: unknown parameter 'on' of <demo type='x'>; allowed: count, scale"),
    ('<float name="on" value="1"/>', (), (), "line 4, <float>: unknown parameter 'on' of <demo type='x'>; allowed: (none)"),
    ('<integer name="count" value="1"/>\n<integer name="count" value="2"/>', None, (),
     "line 5, <integer>: parameter 'count' given twice"),
    ('<collider type="sdf"/>', None, (),
     "line 4, <collider type='sdf'>: unexpected element <collider> inside <demo>; allowed: value elements "
     "(<boolean>, <float>, <integer>, <point>, <string>, <vector>)"),
])
def test12_fill_errors_name_line_element_and_allowed(body, allowed, skip, message):
    reader, demo = _read(body)
    with pytest.raises(DocError) as e:
        reader.fill(demo, Demo, allowed, skip)
    assert str(e.value) == f"d.xml, {message}"


def test13_fill_leaves_skipped_children_to_the_caller_and_build_reports_at_the_node():
    reader, demo = _read('<collider type="sdf"/><integer name="count" value="2"/>')
    assert reader.fill(demo, Demo, skip=("collider",)) == {"count": 2}

    @dataclass
    class Positive:
        count: int = 1

        def __post_init__(self):
            if self.count < 1:
                raise ValueError(f"count must be >= 1, got {self.count}")

    reader, demo = _read('<integer name="count" value="0"/>')
    with pytest.raises(DocError, match=r"^d\.xml, line 3, <demo type='x'>: count must be >= 1, got 0$"):
        reader.build(demo, Positive, **reader.fill(demo, Positive))
