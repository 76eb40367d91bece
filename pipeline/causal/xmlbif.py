"""XMLBIF text of a network, written without pgmpy (importing pgmpy costs seconds: sklearn,
scipy.stats and a scan of every installed package's metadata; writing the file needs none
of it).

The text is byte for byte what pgmpy 1.1's `XMLBIFWriter` writes for the same network
(tested against it): variables and definitions sorted by name, an empty PROPERTY, each
CPT's values column by column (one parent configuration after another, the last parent
varying fastest), as Python prints floats (shortest repr, read back bit for bit), and state
names made XMLBIF-valid the same way (each run of characters other than ASCII letters,
digits and "_" becomes "_").
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as etree
from io import BytesIO
from pathlib import Path
from typing import Mapping, Protocol, Sequence

import numpy as np


class _CPT(Protocol):
    parents: Sequence[str]
    table: np.ndarray  # shape (r, *r_parents)


def _state_name(state: str) -> str:
    return re.sub(r"[^A-Za-z0-9_]+", "_", str(state))


def _indent(elem: etree.Element, level: int = 0) -> None:
    # pgmpy's in-place pretty printer (two spaces a level).
    i = "\n" + level * "  "
    if len(elem):
        if not elem.text or not elem.text.strip():
            elem.text = i + "  "
        if not elem.tail or not elem.tail.strip():
            elem.tail = i
        for child in elem:
            _indent(child, level + 1)
        if not child.tail or not child.tail.strip():
            child.tail = i
    elif level and (not elem.tail or not elem.tail.strip()):
        elem.tail = i


def xmlbif_text(nodes: Sequence[str], states: Mapping[str, Sequence[str]], cpts: Mapping[str, _CPT], name: str = "UNTITLED") -> str:
    """The XMLBIF document of the network `cpts` (node -> CPT with .parents and .table)."""
    root = etree.Element("BIF", attrib={"VERSION": "0.3"})
    network = etree.SubElement(root, "NETWORK")
    etree.SubElement(network, "NAME").text = name
    for var in sorted(nodes):
        tag = etree.SubElement(network, "VARIABLE", attrib={"TYPE": "nature"})
        etree.SubElement(tag, "NAME").text = var
        for s in states[var]:
            etree.SubElement(tag, "OUTCOME").text = _state_name(s)
        etree.SubElement(tag, "PROPERTY")
    for var in sorted(nodes):
        c = cpts[var]
        definition = etree.SubElement(network, "DEFINITION")
        etree.SubElement(definition, "FOR").text = var
        for parent in c.parents:
            etree.SubElement(definition, "GIVEN").text = parent
        values = np.asarray(c.table, dtype=np.float64).reshape(len(states[var]), -1).ravel("F")
        etree.SubElement(definition, "TABLE").text = "".join(str(v) + " " for v in values)
    _indent(root)
    f = BytesIO()
    etree.ElementTree(root).write(f, encoding="utf-8", xml_declaration=True)
    return f.getvalue().decode("utf-8")


def write_xmlbif(path: str | Path, nodes: Sequence[str], states: Mapping[str, Sequence[str]], cpts: Mapping[str, _CPT]) -> None:
    """Write the network as XMLBIF to `path` (the caller makes it atomic)."""
    Path(path).write_text(xmlbif_text(nodes, states, cpts), encoding="utf-8")
