"""The one error type of the contract."""

from __future__ import annotations

REJECT_KINDS = ("malformed", "version", "stale", "duplicate", "ahead", "out_of_bounds", "foreign")
"""Why a message can be rejected; each kind has its own drop counter on the stats topic
(``foreign``: tagged with another run's stream, see msgs_py.codecs.stream_of)."""


class ContractError(ValueError):
    """A message or spec that breaks the topic contract.

    ``kind`` is one of :data:`REJECT_KINDS` (it selects the drop counter); the message says
    precisely what was wrong and what was expected.
    """

    def __init__(self, kind: str, reason: str) -> None:
        if kind not in REJECT_KINDS:
            raise ValueError(f"unknown reject kind {kind!r}; valid: {REJECT_KINDS}")
        super().__init__(reason)
        self.kind = kind
        self.reason = reason
