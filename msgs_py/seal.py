"""The run token: the agent's state and a checkpoint to restore travel sealed between the agent and
the trainer it was started with (issue 13 C).

Anyone on a ROS domain can call ``agent/save`` and read ``agent/state``, and publish on
``agent/restore``. With a run token shared by the two nodes (a file both read, never a ROS
parameter: parameters can be read by anyone on the domain), the state the agent publishes and the
checkpoint the trainer serves are AES-256-GCM sealed under a key derived from the token (scrypt,
salted with the namespace), bound to the sitting's stream id. A node without the token can neither
read a sealed state nor forge a restore; the receiving node refuses what does not open and counts
it. The files on disk stay plain.
"""

from __future__ import annotations

import hashlib
import os
import secrets
import stat
from pathlib import Path

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

MAGIC = b"CEA-SEALED-1\n"
"""First bytes of a sealed message (a checkpoint envelope never starts with them)."""
STATE = "state"
"""Purpose of the agent's state on agent/state (agent -> trainer)."""
RESTORE = "restore"
"""Purpose of a checkpoint on agent/restore (trainer -> agent)."""
_NONCE = 12


class SealError(ValueError):
    """A message that does not open under this node's token (or is sealed where no token is set)."""


def is_sealed(data: bytes) -> bool:
    """Whether ``data`` is a sealed message (by its first bytes)."""
    return data.startswith(MAGIC)


class RunSeal:
    """Seals and opens messages under one run token for one namespace."""

    def __init__(self, token: str, ns: str, stream: str = "") -> None:
        if len(token) < 16:
            raise ValueError(f"a run token needs at least 16 characters, got {len(token)}: use write_token_file")
        self.ns, self.stream = ns, stream  # the stream binds a message to its sitting (no replay across)
        salt = b"cea-ros run token/" + ns.encode()
        key = hashlib.scrypt(token.encode(), salt=salt, n=2**14, r=8, p=1, dklen=32)
        self._aead = AESGCM(key)

    @classmethod
    def from_file(cls, path: str, ns: str, stream: str = "") -> RunSeal | None:
        """The seal of the token in ``path`` (None when ``path`` is empty: no token, nothing sealed)."""
        return cls(read_token_file(path), ns, stream) if path else None

    def _aad(self, purpose: str) -> bytes:
        if purpose not in (STATE, RESTORE):
            raise ValueError(f"purpose must be {STATE!r} or {RESTORE!r}, got {purpose!r}")
        return MAGIC + purpose.encode() + b"/" + self.ns.encode() + b"/" + self.stream.encode()

    def seal(self, purpose: str, payload: bytes) -> bytes:
        """``payload`` encrypted and authenticated for ``purpose`` (a fresh nonce each time)."""
        nonce = os.urandom(_NONCE)
        return MAGIC + nonce + self._aead.encrypt(nonce, payload, self._aad(purpose))

    def open(self, purpose: str, data: bytes) -> bytes:
        """The payload of a message sealed for ``purpose`` under this token; :class:`SealError` otherwise."""
        aad = self._aad(purpose)
        if not is_sealed(data):
            raise SealError("not sealed: this node has a run token, so it takes only sealed messages from its peer")
        body = data[len(MAGIC) :]
        try:
            return self._aead.decrypt(body[:_NONCE], body[_NONCE:], aad)
        except (InvalidTag, ValueError):
            raise SealError(
                f"does not open under this run's token (another token, another namespace than {self.ns!r} "
                f"or sitting than stream {self.stream!r}, not a {purpose} message, or altered)"
            ) from None


def read_token_file(path: str) -> str:
    """The token in ``path``; refuses a missing or empty file and one others may read."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        token = p.read_text().strip()
    except OSError as exc:
        raise ValueError(f"cannot read the run token file {path}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"the run token file {path} can be read by others: chmod 600 {path}")
    if not token:
        raise ValueError(f"the run token file {path} is empty: put one line of at least 16 characters in it")
    return token


def write_token_file(path: Path) -> str:
    """Write a new random token to ``path`` (mode 600, replacing any) and return it."""
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)
    return token
