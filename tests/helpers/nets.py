"""Tiny SUMO nets built in tests with the eclipse-sumo wheel's netconvert."""

from __future__ import annotations

import subprocess
from pathlib import Path

import sumolib


def plain_net(directory: Path, name: str, nodes_xml: str, edges_xml: str) -> Path:
    """netconvert on plain-XML nodes and edges (the ``<nodes>``/``<edges>`` bodies), one lane
    each way paired with ``--opposites.guess``, no U-turns: ``directory/name.net.xml``."""
    (directory / f"{name}.nod.xml").write_text(f"<nodes>\n{nodes_xml}\n</nodes>\n")
    (directory / f"{name}.edg.xml").write_text(f"<edges>\n{edges_xml}\n</edges>\n")
    out = directory / f"{name}.net.xml"
    subprocess.run([sumolib.checkBinary("netconvert"), "--node-files", f"{name}.nod.xml",
                    "--edge-files", f"{name}.edg.xml", "--opposites.guess", "true",
                    "--no-turnarounds", "true", "-o", out.name], cwd=directory, check=True,
                   capture_output=True)
    return out


def osm_net(osm_file: Path, out: Path, *options: str) -> Path:
    """``netconvert --osm-files`` with its defaults (plus ``options``) into ``out``."""
    subprocess.run([sumolib.checkBinary("netconvert"), "--osm-files", str(osm_file), *options,
                    "-o", str(out)], check=True, capture_output=True)
    return out
