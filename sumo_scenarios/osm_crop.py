"""Crop an OpenStreetMap XML extract to a few ways (and their nodes) for a shipped road.

How ``malbun_road.osm`` was made (the source: the Liechtenstein extract of 2013-08-03 that
osm2pgsql's source ships as test data; ``apt-get source osm2pgsql`` on Debian bookworm)::

    python sumo_scenarios/osm_crop.py liechtenstein-2013-08-03.osm.bz2 --ways 3204 \\
        --place "Malbunstrasse, Steg - Malbun (Triesenberg), Liechtenstein" \\
        --source "tests/data/liechtenstein-2013-08-03.osm.bz2 (a snapshot of 2013-08-03, \\
ids renumbered) in the osm2pgsql 1.8.0 source package (Debian bookworm, \\
osm2pgsql_1.8.0+ds.orig.tar.xz)" --out sumo_scenarios/malbun_road.osm

Only the named ways and the nodes they reference are kept, with their attributes and tags as
in the source (whose ids were renumbered: they are not live OpenStreetMap ids):
side roads, buildings and land use are dropped, so netconvert makes one edge per direction
and no junctions. The header comment carries the ODbL attribution that OpenStreetMap data
needs wherever it is shipped. Pure Python (xml.etree), reads .osm or .osm.bz2.
"""

from __future__ import annotations

import argparse
import bz2
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path
from xml.sax.saxutils import quoteattr

from overtake.files import atomic_write_text

ATTRIBUTION = "© OpenStreetMap contributors, ODbL 1.0 (https://opendatacommons.org/licenses/odbl/1-0/)"


def _read(path: Path) -> ET.Element:
    if path.suffix == ".bz2":
        with bz2.open(path, "rb") as f:
            return ET.parse(f).getroot()
    return ET.parse(path).getroot()


def _element(el: ET.Element, indent: str) -> str:
    attrs = "".join(f" {k}={quoteattr(v)}" for k, v in el.attrib.items())
    children = list(el)
    if not children:
        return f"{indent}<{el.tag}{attrs}/>\n"
    inner = "".join(_element(c, indent + " ") for c in children)
    return f"{indent}<{el.tag}{attrs}>\n{inner}{indent}</{el.tag}>\n"


def crop(root: ET.Element, way_ids: list[str], place: str, source: str) -> str:
    """The OSM XML text of ``way_ids`` (in that order) and their nodes, with a header."""
    ways = {w.get("id"): w for w in root.iter("way")}
    missing = [w for w in way_ids if w not in ways]
    if missing:
        raise ValueError(f"ways not in the source: {', '.join(missing)}")
    refs = {nd.get("ref") for w in way_ids for nd in ways[w].iter("nd")}
    nodes = [n for n in root.iter("node") if n.get("id") in refs]
    if len(nodes) != len(refs):
        raise ValueError("the source lacks nodes of the ways")
    lats = [float(n.attrib["lat"]) for n in nodes]
    lons = [float(n.attrib["lon"]) for n in nodes]
    note = (f"OpenStreetMap data {ATTRIBUTION}. {place}. OSM way(s) {', '.join(way_ids)} and "
            "their nodes, cropped with sumo_scenarios/osm_crop.py (everything else dropped) "
            f"from {source}.")
    lines = textwrap.wrap(note, width=90)
    header = ('<?xml version="1.0" encoding="UTF-8"?>\n<!-- ' + "\n     ".join(lines)
              + " -->\n")
    body = (f'<osm version="0.6" generator="overtake osm_crop.py" '
            f'copyright="OpenStreetMap and contributors" '
            f'license="http://opendatacommons.org/licenses/odbl/1-0/">\n'
            f' <bounds minlat="{min(lats):.7f}" minlon="{min(lons):.7f}" '
            f'maxlat="{max(lats):.7f}" maxlon="{max(lons):.7f}"/>\n')
    body += "".join(_element(n, " ") for n in nodes)
    body += "".join(_element(ways[w], " ") for w in way_ids)
    return header + body + "</osm>\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help=".osm or .osm.bz2 extract")
    parser.add_argument("--ways", required=True, help="comma-separated way ids, in order")
    parser.add_argument("--place", required=True, help="what the ways are, for the header")
    parser.add_argument("--source", dest="source_note", required=True,
                        help="where the extract came from, for the header")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        text = crop(_read(args.source), args.ways.split(","), args.place, args.source_note)
    except (OSError, ET.ParseError, ValueError) as exc:
        print(f"error: {args.source}: {exc}", file=sys.stderr)
        return 2
    atomic_write_text(args.out, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
