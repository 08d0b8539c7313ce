"""Reading scenario files (sumolib): XML checks, the signal's program, traffic lights, tripinfo trip delay."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from sim_bridge.backends.sumo.config import SumoConfig


def _xml_root_tag(path: str, what: str, flag: str, valid: str) -> str:
    """Check that ``path`` is a readable, well-formed XML file (parsing all of it); return its root tag.
    (ElementTree here: sumolib's readers skip what they do not match, so they cannot vouch for a file.)"""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what} file {path!r} not found; pass {flag} an existing {valid}")
    root_tag = ""
    try:
        for _, elem in ET.iterparse(str(p), events=("start",)):
            root_tag = root_tag or str(elem.tag)
    except ET.ParseError as exc:
        raise ValueError(f"{what} file {path!r} is not well-formed XML ({exc}); pass {flag} a valid {valid}") from None
    except OSError as exc:
        raise ValueError(
            f"{what} file {path!r} cannot be read ({exc.strerror}); pass {flag} a readable {valid}"
        ) from None
    return root_tag


def read_program(net: str, ts_id: str) -> list[tuple[str, float]]:
    """The first static program of ``ts_id`` in ``net`` as ``(state, duration_s)`` phases."""
    import sumolib

    for tl in sumolib.xml.parse(net, "tlLogic"):
        if tl.id == ts_id:
            return [(str(ph.state or ""), float(ph.duration or 0)) for ph in (tl.phase or [])]
    return []


def traffic_lights(net: str) -> list[str]:
    """Ids of the traffic lights defined in ``net`` (in file order, no duplicates)."""
    import sumolib

    ids: list[str] = []
    for tl in sumolib.xml.parse(net, "tlLogic"):
        if tl.id not in ids:
            ids.append(str(tl.id))
    return ids


def check_scenario_files(config: SumoConfig) -> list[str]:
    """Validate the net and route files; return the ids of the traffic lights to control (one, or
    with ``signals`` ``all`` every one of the net). ValueError on bad input."""
    tag = _xml_root_tag(config.net, "net", "--net", "SUMO network (.net.xml)")
    if tag != "net":
        raise ValueError(f"net file {config.net!r} has root <{tag}>, not <net>; pass --net a SUMO .net.xml file")
    if not config.route_files:
        raise ValueError("no route file given; pass --route a SUMO route file (.rou.xml)")
    for route in config.route_files:
        tag = _xml_root_tag(route, "route", "--route", "SUMO route file (.rou.xml)")
        if tag not in ("routes", "additional"):
            raise ValueError(f"route file {route!r} has root <{tag}>, not <routes>; pass --route a SUMO .rou.xml file")
    lights = traffic_lights(config.net)
    if not lights:
        raise ValueError(f"net file {config.net!r} has no traffic light; there is nothing to control")
    if config.signals == "one" and len(lights) != 1:
        raise ValueError(
            f"net file {config.net!r} has {len(lights)} traffic lights ({', '.join(lights[:5])}); "
            "pass --signals all to control every one of them (one namespace each)"
        )
    return lights


def trip_delay(tripinfo: str | Path) -> tuple[float, int]:
    """Average ``timeLoss + departDelay`` over every ``tripinfo`` row, and the number of rows.

    With ``--tripinfo-output.write-unfinished`` and ``write-undeparted`` SUMO writes a row for
    every vehicle that was due: arrived, still running (delay so far) and never inserted
    (departDelay = end - scheduled departure, timeLoss 0).
    """
    import sumolib

    total, count = 0.0, 0
    for trip in sumolib.xml.parse(str(tripinfo), "tripinfo"):
        depart_delay = float(trip.departDelay or 0)
        if depart_delay >= 0.0:  # a negative delay would be a vehicle not yet due: not counted
            total += float(trip.timeLoss or 0) + depart_delay
            count += 1
    return (total / count if count else 0.0), count
