"""One publisher per role: a node watches the role topics it listens to and names any second
publisher on them (another bridge on the same namespace, a forged spec, a second agent).

rclpy (Jazzy) hands a subscription callback no publisher id, so a message cannot be traced to its
sender; what the graph can tell is who publishes on a topic. Checked at the node's stats period.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


class RoleWatch:
    """Watches ``topics`` of ``node``: more than one publisher on any of them is a conflict."""

    def __init__(self, node: Any, topics: Sequence[str], fatal: bool = False) -> None:
        self._node = node
        self.topics = tuple(topics)
        self.fatal = fatal
        self.conflicts = 0  # checks that found a topic with more than one publisher
        self.conflict = ""  # the conflict now, in words ("" while there is none)
        self.seen: list[str] = []  # every distinct conflict seen, in words
        self._reported: set[tuple[str, tuple[str, ...]]] = set()

    def check(self) -> str:
        """Look at the graph now; returns the conflict in words (logged once per set of publishers)."""
        found = []
        for topic in self.topics:
            pubs = self._node.get_publishers_info_by_topic(topic)
            if len(pubs) > 1:
                names = tuple(sorted(f"{p.node_namespace.rstrip('/')}/{p.node_name}" for p in pubs))
                found.append(f"{len(pubs)} publishers on {topic}: {', '.join(names)}")
                key = (topic, names)
                if key not in self._reported:
                    self._reported.add(key)
                    self.seen.append(found[-1])
                    self._node.get_logger().error(
                        f"{found[-1]}; one is not this run's (another stack on this namespace and domain?)"
                        + (" - stopping (exclusive_roles)" if self.fatal else "")
                    )
        self.conflict = "; ".join(found)
        self.conflicts += int(bool(found))
        return self.conflict

    def stats(self) -> dict[str, int | str]:
        """For the stats topic."""
        return {"role_conflicts": self.conflicts, "role_conflict": "; ".join(self.seen)}
