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


def user_routes(path: Path, fwd_edges: str, bwd_edges: str, oncoming_veh_per_hour: int,
                mine_depart_s: float, truck_depart_s: float | None = None) -> Path:
    """A user's routes file for ``overtake attach`` on a two-way road: an oncoming flow of
    cars that do not overtake, the vehicle "mine" to attach (14 m/s), and optionally a slow
    truck (7 m/s) 60 m ahead of it."""
    truck = "" if truck_depart_s is None else f"""
        <vType id="truck" vClass="truck" length="10" width="2.4" maxSpeed="7" sigma="0"
               lcOpposite="0"/>
        <vehicle id="truck" type="truck" route="fwd" depart="{truck_depart_s:g}"
                 departSpeed="max" departPos="120"/>"""
    path.write_text(f"""<routes>
        <vType id="car" length="4.5" width="1.8" maxSpeed="16" speedDev="0" lcOpposite="0"/>
        <vType id="mine" length="4.8" width="1.9" maxSpeed="14"/>
        <route id="fwd" edges="{fwd_edges}"/>
        <route id="bwd" edges="{bwd_edges}"/>
        <flow id="onc" type="car" route="bwd" begin="0" end="3600"
              vehsPerHour="{oncoming_veh_per_hour}" departSpeed="max"/>{truck}
        <vehicle id="mine" type="mine" route="fwd" depart="{mine_depart_s:g}" departSpeed="10"
                 departPos="60"/>
    </routes>""")
    return path
