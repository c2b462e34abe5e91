"""Post-build fixes to a pythonfmu FMU archive.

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
import html
import io
import uuid
import zipfile
from pathlib import Path
from typing import Iterable, Mapping, Sequence
from xml.dom.minidom import parseString
from xml.etree import ElementTree as ET

__all__ = ["finalize_model_description", "content_guid", "read_fmu", "write_fmu",
           "documentation_html", "BASE_UNITS"]

# SI base-unit exponents of the units the models use; a unit not listed here is
# still declared, only without a <BaseUnit> (FMI 2.0 makes BaseUnit optional).
BASE_UNITS: dict[str, dict[str, str]] = {
    "1": {},
    "rad": {"rad": "1"},
    "deg": {"rad": "1", "factor": "0.017453292519943295"},
    "s": {"s": "1"},
    "1/s": {"s": "-1"},
    "rad/s": {"rad": "1", "s": "-1"},
    "deg/s": {"rad": "1", "s": "-1", "factor": "0.017453292519943295"},
    "rad/s2": {"rad": "1", "s": "-2"},
    "1/rad": {"rad": "-1"},
    "m": {"m": "1"},
    "m/s": {"m": "1", "s": "-1"},
    "ft/s": {"m": "1", "s": "-1", "factor": "0.3048"},
    "ft": {"m": "1", "factor": "0.3048"},
}

_GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"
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
            base = BASE_UNITS.get(name)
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
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(entries):
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            # Unix permissions rw-r--r-- (shared libraries need no x bit to be dlopen-ed).
            info.external_attr = 0o644 << 16
            zf.writestr(info, entries[name])
    Path(path).write_bytes(buffer.getvalue())
    return guid


def documentation_html(title: str, summary: str, sections: Iterable[tuple[str, str]],
                       variables: Sequence) -> bytes:
    """``documentation/index.html``: prose sections and a generated variable table.

    Parameters
    ----------
    title : str
    summary : str
        First paragraph (plain text).
    sections : iterable of (str, str)
        (heading, HTML body) pairs, written in order before the variable table.
    variables : sequence of InterfaceVariable

    Returns
    -------
    bytes
        UTF-8 HTML.
    """
    esc = html.escape
    rows = []
    for vr, v in enumerate(variables):
        bounds = ""
        if v.min is not None or v.max is not None:
            bounds = f"[{'' if v.min is None else v.min}, {'' if v.max is None else v.max}]"
        start = "" if v.start is None else repr(v.start) if v.type == "String" else str(v.start)
        rows.append(
            "<tr>" + "".join(f"<td>{esc(str(c))}</td>" for c in (
                v.name, vr, v.type, v.causality, v.variability, v.unit or "", start, bounds,
                v.description)) + "</tr>")
    body = "\n".join(f"<h2>{esc(h)}</h2>\n{b}" for h, b in sections)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{esc(title)}</title>
<style>body{{font-family:sans-serif;max-width:70em;margin:auto}}
table{{border-collapse:collapse}}td,th{{border:1px solid #999;padding:2px 6px;font-size:90%}}</style>
</head><body>
<h1>{esc(title)}</h1>
<p>{esc(summary)}</p>
{body}
<h2>Variables</h2>
<table>
<tr><th>name</th><th>value reference</th><th>type</th><th>causality</th><th>variability</th>
<th>unit</th><th>start</th><th>[min, max]</th><th>description</th></tr>
{chr(10).join(rows)}
</table>
</body></html>
"""
    return page.encode("utf-8")
