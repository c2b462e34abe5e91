"""FMU archive utilities shared by the filter FMU (pythonfmu) and the plant FMU (C).

One unit table (:data:`UNIT_SYMBOLS`, :func:`parse_unit`, :func:`base_unit`,
:func:`ratio_unit`), one reproducible zip writer (:func:`write_zip`), one content GUID
(:func:`content_guid`) and one check that text can be written into XML
(:func:`xml_text`), for both FMUs.

pythonfmu 0.7.0 writes a modelDescription.xml without units, without
``InitialUnknowns`` for calculated parameters, with a random ``uuid1`` GUID and the
build time; its zip has file-system order and time stamps.  The functions here
rewrite the archive so that

* every Real variable carries a ``unit`` declared in ``<UnitDefinitions>``, and
  parameters carry their ``min``/``max``;
* ``ModelStructure`` is complete (``fmpy.validation.validate_fmu`` finds nothing);
* the GUID is derived from the archive's content and no build time is written, so
  the same input gives a byte-identical modelDescription.xml -- and FMU -- on every
  rebuild (the pythonfmu binary does not compare the GUID passed to
  ``fmi2Instantiate`` with anything, so any stable value works);
* ``documentation/index.html`` describes the FMU and tabulates its variables.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import re
import uuid
import zipfile
from pathlib import Path
from typing import Iterable, Mapping, Sequence
from xml.dom.minidom import parseString
from xml.etree import ElementTree as ET

__all__ = ["finalize_model_description", "content_guid", "read_fmu", "write_fmu",
           "write_zip", "documentation_html", "BASE_UNITS", "UNIT_SYMBOLS", "GUID_PLACEHOLDER",
           "parse_unit", "format_unit", "ratio_unit", "base_unit", "xml_text"]

# FMI 2.0 BaseUnit (value_SI = factor * value + offset) of the unit symbols we can
# resolve: symbol -> (SI base-unit exponents, factor).  Compound units ("rad/s2", "1/s",
# "kg.m2", "rad/(deg.s)") are products of powers of these symbols (:func:`parse_unit`).
# A unit not resolvable here is still declared, only without a <BaseUnit> (FMI 2.0 makes
# BaseUnit optional).  This is the project's one unit table: the filter FMU
# (:func:`finalize_model_description`) and the plant FMU (``fdf_fmu.fmu.plant``) use it.
UNIT_SYMBOLS: dict[str, tuple[dict[str, int], float]] = {
    "rad": ({"rad": 1}, 1.0), "deg": ({"rad": 1}, math.pi / 180.0),
    "s": ({"s": 1}, 1.0), "min": ({"s": 1}, 60.0), "h": ({"s": 1}, 3600.0),
    "m": ({"m": 1}, 1.0), "km": ({"m": 1}, 1000.0), "ft": ({"m": 1}, 0.3048),
    "kg": ({"kg": 1}, 1.0), "g": ({"kg": 1}, 1e-3), "N": ({"kg": 1, "m": 1, "s": -2}, 1.0),
    "K": ({"K": 1}, 1.0), "A": ({"A": 1}, 1.0),
    "W": ({"kg": 1, "m": 2, "s": -3}, 1.0), "Pa": ({"kg": 1, "m": -1, "s": -2}, 1.0),
}
_UNIT_FACTOR = re.compile(r"^([A-Za-z]+)(-?\d+)?$")


def parse_unit(text: str) -> dict[str, int] | None:
    """Exponents of the symbols of a unit in the simple Modelica-like form.

    Parameters
    ----------
    text : str
        ``"rad/s"``, ``"m/s2"``, ``"kg.m2"``, ``"rad/(deg.s)"``, ``"1/s"``, ``"1"``.

    Returns
    -------
    dict of str to int or None
        ``{symbol: exponent}`` without zero exponents (``{}`` for ``"1"``); None if
        the string is not of that form.
    """
    parts = text.strip().split("/", 1)
    out: dict[str, int] = {}
    for k, part in enumerate(parts):
        part = part.strip()
        if part.startswith("(") and part.endswith(")"):
            part = part[1:-1]
        sign = 1 if k == 0 else -1
        if part == "1":
            continue
        for factor in re.split(r"[.*]", part):
            m = _UNIT_FACTOR.match(factor.strip())
            if not m:
                return None
            out[m.group(1)] = out.get(m.group(1), 0) + sign * int(m.group(2) or 1)
    return {s: e for s, e in out.items() if e != 0}


def format_unit(exps: Mapping[str, int]) -> str:
    """The unit string of symbol exponents: ``{"rad": 1, "s": -2}`` -> ``"rad/s2"``."""
    num = [(s, e) for s, e in sorted(exps.items()) if e > 0]
    den = [(s, -e) for s, e in sorted(exps.items()) if e < 0]
    fmt = lambda items: ".".join(s if e == 1 else f"{s}{e}" for s, e in items)
    top = fmt(num) or "1"
    if not den:
        return top
    bottom = fmt(den)
    return f"{top}/({bottom})" if len(den) > 1 else f"{top}/{bottom}"


def ratio_unit(numerator: str, denominator: str) -> str:
    """Unit of ``numerator / (denominator * s)``: of an entry of a state matrix.

    Units that :func:`parse_unit` cannot read are combined textually,
    ``"(num)/((den).s)"``.
    """
    a, b = parse_unit(numerator), parse_unit(denominator)
    if a is None or b is None:
        return f"({numerator})/(({denominator}).s)"
    exps = dict(a)
    for s, e in b.items():
        exps[s] = exps.get(s, 0) - e
    exps["s"] = exps.get("s", 0) - 1
    return format_unit({s: e for s, e in exps.items() if e != 0})


def base_unit(name: str) -> dict[str, str] | None:
    """Attributes of the ``<BaseUnit>`` of a unit, or None if it cannot be resolved.

    Parameters
    ----------
    name : str
        A unit string (see :func:`parse_unit`).

    Returns
    -------
    dict of str to str or None
        SI exponents (``"rad"``, ``"s"``, ...) and, if not 1, ``"factor"`` as strings,
        ready for an XML element; ``{}`` for ``"1"``; None for a unit with an unknown
        symbol or an unreadable form.
    """
    exps = parse_unit(name)
    if exps is None:
        return None
    si: dict[str, int] = {}
    factor = 1.0
    for sym, e in exps.items():
        if sym not in UNIT_SYMBOLS:
            return None
        base, f = UNIT_SYMBOLS[sym]
        factor *= f ** e
        for b, be in base.items():
            si[b] = si.get(b, 0) + be * e
    attrs = {b: str(e) for b, e in sorted(si.items()) if e != 0}
    if factor != 1.0:
        attrs["factor"] = repr(factor)
    return attrs


#: BaseUnit attributes of the units the packaged models use (kept for importers of the
#: old table; :func:`base_unit` resolves any unit built from :data:`UNIT_SYMBOLS`).
BASE_UNITS: dict[str, dict[str, str]] = {
    name: base_unit(name) for name in (
        "1", "rad", "deg", "s", "1/s", "rad/s", "deg/s", "rad/s2", "1/rad", "m", "m/s",
        "ft/s", "ft")}


# Characters XML 1.0 can hold (section 2.2, production [2]); anything else (NUL, other
# C0 controls, lone surrogates, U+FFFE/U+FFFF) makes the document ill-formed whatever
# escaping is used, so it is refused rather than silently dropped.
_XML_ILLEGAL = re.compile("[^\u0009\u000A\u000D\u0020-\uD7FF\uE000-\uFFFD"
                          "\U00010000-\U0010FFFF]")
_LINE_BREAKS = re.compile(r"[\r\n\t]+")


def xml_text(text: str, what: str, *, fold_whitespace: bool = True,
             error: type[Exception] = ValueError) -> str:
    """Check that a string can be written into XML/HTML (it is escaped by the writer).

    Parameters
    ----------
    text : str
        Free text from a model file (a name, description or unit).
    what : str
        What the text is, for the error message (e.g. ``"states[2].description"``).
    fold_whitespace : bool, optional
        Replace runs of tabs and line breaks by one space (FMI descriptions must be
        one line; fmpy's validation refuses line breaks).  If False, tabs and line
        breaks are refused like the other control characters.
    error : type of Exception, optional
        The exception class to raise.

    Returns
    -------
    str
        The text, folded if asked; escaping is left to the XML or HTML writer.

    Raises
    ------
    error
        ``text`` is not a str or holds a character XML 1.0 cannot hold (or, with
        ``fold_whitespace=False``, a tab or line break); the message names ``what``,
        the character and the text.
    """
    if not isinstance(text, str):
        raise error(f"{what} must be a string, got {type(text).__name__} {text!r:.80}")
    if fold_whitespace:
        text = _LINE_BREAKS.sub(" ", text)
    bad = _XML_ILLEGAL.search(text) or (None if fold_whitespace else _LINE_BREAKS.search(text))
    if bad:
        raise error(f"{what} = {text!r:.200} holds the character {bad.group(0)!r} "
                    f"(U+{ord(bad.group(0)[0]):04X}) at position {bad.start()}, which "
                    "cannot be written into modelDescription.xml or the documentation; "
                    "remove it from the model file")
    return text


GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"
_GUID_PLACEHOLDER = GUID_PLACEHOLDER
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip can hold: no build time leaks


def _fmt(x: float) -> str:
    return f"{float(x):.17g}"


def finalize_model_description(xml: bytes, variables: Sequence) -> bytes:
    """Add units, bounds and InitialUnknowns; drop the build time; GUID placeholder.

    Parameters
    ----------
    xml : bytes
        modelDescription.xml as pythonfmu wrote it.
    variables : sequence of InterfaceVariable
        The FMU's variables in value-reference order (``unit``, ``min``, ``max``,
        ``causality``, ``initial`` are used).

    Returns
    -------
    bytes
        The rewritten XML with ``guid`` set to a placeholder; :func:`content_guid`
        computes the final value and :func:`write_fmu` substitutes it.
    """
    root = ET.fromstring(xml)
    for element in root.iter():
        # pythonfmu's own pretty-printing would be indented a second time.
        if element.text is not None and not element.text.strip():
            element.text = None
        if element.tail is not None and not element.tail.strip():
            element.tail = None
    root.attrib.pop("generationDateAndTime", None)
    root.set("guid", _GUID_PLACEHOLDER)

    scalars = root.find("ModelVariables").findall("ScalarVariable")
    if len(scalars) != len(variables):
        raise ValueError(f"modelDescription has {len(scalars)} variables, "
                         f"the interface {len(variables)}")
    units: list[str] = []
    for sv, var in zip(scalars, variables):
        if sv.get("name") != var.name:
            raise ValueError(f"variable order differs: {sv.get('name')} vs {var.name}")
        typed = sv.find(var.type)
        if var.type == "Real" and var.unit:
            typed.set("unit", var.unit)
            if var.unit not in units:
                units.append(var.unit)
        if var.type == "Real" and typed.get("start") is not None and var.start is not None:
            # pythonfmu writes 16 digits, 1-2 ulp off some values; the shortest exact
            # text, as the native FMU's XML has it
            typed.set("start", repr(float(var.start)))
        if var.type in ("Real", "Integer"):
            conv = _fmt if var.type == "Real" else (lambda x: str(int(x)))
            if var.min is not None:
                typed.set("min", conv(var.min))
            if var.max is not None:
                typed.set("max", conv(var.max))

    if units:
        unit_defs = ET.Element("UnitDefinitions")
        for name in sorted(units):
            unit = ET.SubElement(unit_defs, "Unit", {"name": name})
            base = base_unit(name)
            if base:
                ET.SubElement(unit, "BaseUnit", base)
        # FMI 2.0 schema order: ModelExchange?, CoSimulation?, UnitDefinitions?, ...
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, unit_defs)

    structure = root.find("ModelStructure")
    unknowns = [i for i, var in enumerate(variables, 1)
                if var.causality == "calculatedParameter"
                or (var.causality == "output" and var.initial in (None, "calculated", "approx"))]
    if unknowns:
        init = ET.SubElement(structure, "InitialUnknowns")
        for index in unknowns:
            # A calculated parameter here depends on nothing the importer sets.
            ET.SubElement(init, "Unknown", {"index": str(index), "dependencies": ""})

    text = ET.tostring(root, encoding="unicode")
    return parseString(text).toprettyxml(indent="  ", encoding="UTF-8")


def content_guid(entries: Mapping[str, bytes]) -> str:
    """A GUID derived from every file of the FMU (modelDescription with placeholder).

    Parameters
    ----------
    entries : mapping of str to bytes
        Archive member name -> content.

    Returns
    -------
    str
        ``{xxxxxxxx-xxxx-5xxx-xxxx-xxxxxxxxxxxx}``, stable for stable content.
    """
    digest = hashlib.sha256()
    for name in sorted(entries):
        digest.update(name.encode("utf-8") + b"\0")
        digest.update(hashlib.sha256(entries[name]).digest())
    return "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=5)) + "}"


def read_fmu(path: Path) -> dict[str, bytes]:
    """All members of an FMU archive (files only), name -> bytes."""
    with zipfile.ZipFile(path) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}


def write_fmu(path: Path, entries: Mapping[str, bytes]) -> str:
    """Write a reproducible FMU: content GUID, sorted members, fixed time stamps.

    Parameters
    ----------
    path : Path
        Archive to (over)write.
    entries : mapping of str to bytes
        Members; ``modelDescription.xml`` must hold the GUID placeholder written by
        :func:`finalize_model_description`.

    Returns
    -------
    str
        The GUID written.
    """
    entries = dict(entries)
    md = entries["modelDescription.xml"]
    if _GUID_PLACEHOLDER.encode() not in md:
        raise ValueError("modelDescription.xml has no GUID placeholder")
    guid = content_guid(entries)
    entries["modelDescription.xml"] = md.replace(_GUID_PLACEHOLDER.encode(), guid.encode())
    write_zip(path, entries)
    return guid


def write_zip(path: Path, entries: Mapping[str, bytes], first: str | None = None) -> None:
    """Write a zip archive reproducibly: sorted members, fixed time stamps, rw-r--r--.

    The archive is written to a temporary file beside ``path`` and moved into place,
    so a reader never sees a half-written FMU.

    Parameters
    ----------
    path : Path
        Archive to (over)write.
    entries : mapping of str to bytes
        Member name -> content.
    first : str, optional
        A member written before the sorted others (an SSP's SystemStructure.ssd).
    """
    path = Path(path)
    buffer = io.BytesIO()
    order = sorted(entries, key=lambda n: (n != first, n))
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in order:
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            # Unix permissions rw-r--r-- (shared libraries need no x bit to be dlopen-ed).
            info.external_attr = 0o644 << 16
            zf.writestr(info, entries[name])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)


def render(template: str, **values) -> str:
    """Render one of the templates in ``fdf_fmu/fmu/templates`` (jinja2, autoescaped:
    every value is escaped for HTML/XML; only the template's own markup is markup)."""
    import jinja2
    env = jinja2.Environment(loader=jinja2.PackageLoader("fdf_fmu.fmu", "templates"),
                             autoescape=True, undefined=jinja2.StrictUndefined,
                             keep_trailing_newline=True)
    return env.get_template(template).render(**values)


def rendered_sections(template: str, **values) -> list[tuple[str, str]]:
    """A template of ``@@section <heading>`` blocks as (heading, HTML body) pairs."""
    text = render(template, **values)
    out = []
    for block in text.split("@@section ")[1:]:
        heading, _, body = block.partition("\n")
        out.append((heading.strip(), body.strip()))
    return out


def documentation_html(title: str, summary: str, sections: Iterable[tuple[str, str]],
                       variables: Sequence) -> bytes:
    """``documentation/index.html``: prose sections and a generated variable table.

    Parameters
    ----------
    title : str
    summary : str
        First paragraph (plain text, escaped).
    sections : iterable of (str, str)
        (heading, HTML body) pairs, written in order before the variable table; the
        bodies are HTML already (e.g. from :func:`rendered_sections`), the headings text.
    variables : sequence of InterfaceVariable

    Returns
    -------
    bytes
        UTF-8 HTML.
    """
    from markupsafe import Markup
    rows = []
    for index, v in enumerate(variables):
        # Records that carry their own value reference (the plant's) say it; otherwise
        # the value reference is the position (the pythonfmu FMUs number them so).
        vr = getattr(v, "value_reference", index)
        bounds = ""
        if v.min is not None or v.max is not None:
            bounds = f"[{'' if v.min is None else v.min}, {'' if v.max is None else v.max}]"
        start = "" if v.start is None else repr(v.start) if v.type == "String" else str(v.start)
        rows.append([str(c) for c in (v.name, vr, v.type, v.causality, v.variability,
                                      v.unit or "", start, bounds, v.description)])
    page = render("documentation.html.j2", title=title, summary=summary, rows=rows,
                  sections=[(h, Markup(b)) for h, b in sections])
    return page.encode("utf-8")


def package_version() -> str:
    """The fdf-fmu version an FMU is built from ("0" from a partial checkout)."""
    try:
        from .. import __version__
        return __version__
    except ImportError:  # pragma: no cover - building from a partial checkout
        return "0"


def build_description(identifier: str, sources) -> str:
    """``sources/buildDescription.xml`` of a C FMU: its C files (the headers, the FMI 2.0
    ones included, are beside them, so "." is the only include directory)."""
    files = "\n".join(f'      <SourceFile name="{s}"/>' for s in sources if s.endswith(".c"))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <!-- FMI 3.0 build-description format, used here to document how to rebuild
       the FMI 2.0 binary from this folder alone (the FMI 2.0 headers are here):
         linux64: gcc -shared -fPIC -O2 -std=c99 -I. *.c -lm -o {identifier}.so
         win64:   x86_64-w64-mingw32-gcc -shared -O2 -std=c99 -I. *.c -static-libgcc -lm -o {identifier}.dll -->
  <BuildConfiguration modelIdentifier="{identifier}">
    <SourceFileSet language="C99">
{files}
      <IncludeDirectory name="."/>
    </SourceFileSet>
    <Library name="m"/>
  </BuildConfiguration>
</fmiBuildDescription>
"""
