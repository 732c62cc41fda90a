#!/usr/bin/env python3
"""Writes the netconvert inputs (nodes, edges, connections) of the five benchmark sites.

The XML files beside this script are its output and are what `phaseshift bench generate` reads;
rerun it only to change a layout:  python3 bench/sites/make_defs.py
Every site has a signalised centre node `C` and legs named by compass letter; a leg `L` has a
far node `fL`, optionally a bay node `bL` (where a left-turn bay widens the approach), an
upstream edge `L_up` (fL→bL), the approach `L_in` (bL→C, or fL→C) and the exit `L_out` (C→fL).
Vehicle lanes are numbered from 1 because lane 0 is the sidewalk.
"""
import math, os

HERE = os.path.dirname(os.path.abspath(__file__))

# leg: angle (deg CCW from +x), upstream lanes, approach lanes (right→left, each the exit legs
# it serves), exit lanes, speed (m/s)
SITES = {
    "s7": dict(length=230, bay=75, legs={
        "N": (90, 2, [["W", "S"], ["S"], ["E", "N"]], 2, 13.9),
        "E": (0, 2, [["N", "W"], ["W"], ["S", "E"]], 2, 13.9),
        "S": (270, 2, [["E", "N"], ["N"], ["W", "S"]], 2, 13.9),
        "W": (180, 2, [["S", "E"], ["E"], ["N", "W"]], 2, 13.9),
    }),
    # permissive lefts; the left from S (S→W) is banned
    "s8": dict(length=200, bay=0, legs={
        "N": (90, 2, [["W", "S"], ["S", "E"]], 2, 13.9),
        "E": (0, 2, [["N", "W"], ["W", "S"]], 2, 13.9),
        "S": (270, 2, [["E", "N"], ["N"]], 2, 13.9),
        "W": (180, 2, [["S", "E"], ["E", "N"]], 2, 13.9),
    }),
    # T junction: main road W–E, minor road S
    "s9": dict(length=200, bay=0, legs={
        "W": (180, 2, [["S", "E"], ["E", "W"]], 2, 13.9),
        "E": (0, 2, [["W"], ["S", "E"]], 2, 13.9),
        "S": (270, 2, [["E"], ["W"]], 1, 11.1),
    }),
    # main street W–E with left bays (protected / protected-permissive lefts), side street N–S
    "s10": dict(length=220, bay=65, legs={
        "N": (90, 2, [["W", "S"], ["S", "E"]], 2, 11.1),
        "E": (0, 2, [["N", "W"], ["W"], ["S", "E"]], 2, 13.9),
        "S": (270, 2, [["E", "N"], ["N", "W"]], 2, 11.1),
        "W": (180, 2, [["S", "E"], ["E"], ["N", "W"]], 2, 13.9),
    }),
    # five legs: arterial N–S, arterial W–E (dual lefts on the four arterial approaches), and a
    # south-east connector X; the X U-turn is the one pair without a movement
    "s22": dict(length=200, bay=85, legs={
        "N": (90, 3, [["W", "S"], ["S"], ["S", "X"], ["E"], ["E", "N"]], 3, 16.7),
        "S": (270, 3, [["E", "X"], ["N"], ["N"], ["W"], ["W", "S"]], 3, 16.7),
        "E": (0, 3, [["N", "W"], ["W"], ["W"], ["S"], ["S", "X", "E"]], 3, 13.9),
        "W": (180, 3, [["S", "X"], ["E"], ["E"], ["N"], ["N", "W"]], 3, 13.9),
        "X": (315, 2, [["E", "N"], ["W", "S"]], 2, 11.1),
    }),
}


def turn(entry_angle, exit_angle):
    rel = (exit_angle - (entry_angle + 180)) % 360
    if rel > 180:
        rel -= 360
    return rel  # > 0 left, < 0 right


def write_site(site, spec):
    d = os.path.join(HERE, site)
    os.makedirs(d, exist_ok=True)
    legs = spec["legs"]
    nodes = ['<nodes>', '    <node id="C" x="0.00" y="0.00" type="traffic_light" tl="C"/>']
    edges = ['<edges>']
    cons = ['<connections>']
    for leg, (ang, up, lanes, out, speed) in legs.items():
        a = math.radians(ang)
        far = (spec["length"] * math.cos(a), spec["length"] * math.sin(a))
        nodes.append(f'    <node id="f{leg}" x="{far[0]:.2f}" y="{far[1]:.2f}" type="priority"/>')
        sw = 'sidewalkWidth="2.5"'
        if spec["bay"] > 0 and len(lanes) > up:
            bay = (spec["bay"] * math.cos(a), spec["bay"] * math.sin(a))
            nodes.append(f'    <node id="b{leg}" x="{bay[0]:.2f}" y="{bay[1]:.2f}" type="priority"/>')
            edges.append(f'    <edge id="{leg}_up" from="f{leg}" to="b{leg}" numLanes="{up}" speed="{speed}" {sw}/>')
            edges.append(f'    <edge id="{leg}_in" from="b{leg}" to="C" numLanes="{len(lanes)}" speed="{speed}" {sw}/>')
        else:
            edges.append(f'    <edge id="{leg}_in" from="f{leg}" to="C" numLanes="{len(lanes)}" speed="{speed}" {sw}/>')
        edges.append(f'    <edge id="{leg}_out" from="C" to="f{leg}" numLanes="{out}" speed="{speed}" {sw}/>')
        # connections of the approach: per exit, the serving lanes (right→left) onto exit lanes
        exits = {}
        for i, targets in enumerate(lanes):
            for t in targets:
                exits.setdefault(t, []).append(i + 1)
        for ex, from_lanes in exits.items():
            m = legs[ex][3]
            n = len(from_lanes)
            rel = turn(ang, legs[ex][0]) if ex != leg else 180
            if ex == leg or rel > 30:  # left or U-turn: leftmost exit lanes
                to = list(range(max(1, m - n + 1), m + 1))
            else:  # right or through: rightmost exit lanes
                to = list(range(1, min(n, m) + 1))
            while len(to) < n:
                to.append(to[-1])
            for fl, tl in zip(from_lanes, to):
                cons.append(f'    <connection from="{leg}_in" to="{ex}_out" fromLane="{fl}" toLane="{tl}"/>')
    nodes.append('</nodes>')
    edges.append('</edges>')
    cons.append('</connections>')
    for name, lines in (("nod", nodes), ("edg", edges), ("con", cons)):
        with open(os.path.join(d, f"{site}.{name}.xml"), "w") as f:
            f.write("<!-- written by bench/sites/make_defs.py -->\n" + "\n".join(lines) + "\n")


for site, spec in SITES.items():
    write_site(site, spec)
