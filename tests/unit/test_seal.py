"""The run token's seal: what opens, what is refused, and the token file's rules."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from msgs_py.seal import MAGIC, RESTORE, STATE, RunSeal, SealError, is_sealed, read_token_file, write_token_file

TOKEN = "a-token-of-enough-length"


def test_a_sealed_message_opens_only_under_its_token_namespace_and_purpose() -> None:
    seal = RunSeal(TOKEN, "fake")
    data = seal.seal(STATE, b"the agent's state")
    assert is_sealed(data) and b"the agent's state" not in data
    assert seal.seal(STATE, b"x") != seal.seal(STATE, b"x")  # a fresh nonce each time
    assert RunSeal(TOKEN, "fake").open(STATE, data) == b"the agent's state"
    others = (RunSeal(TOKEN + "!", "fake"), RunSeal(TOKEN, "ego"), RunSeal(TOKEN, "fake", stream="sitting-2"))
    for other, purpose in [(o, STATE) for o in others] + [(seal, RESTORE)]:
        with pytest.raises(SealError, match="does not open under this run's token"):
            other.open(purpose, data)
    altered = data[:-1] + bytes([data[-1] ^ 1])
    with pytest.raises(SealError, match="altered"):
        seal.open(STATE, altered)
    with pytest.raises(SealError, match="not sealed"):
        seal.open(STATE, b"a plain checkpoint")
    with pytest.raises(SealError):
        seal.open(STATE, MAGIC + b"short")
    with pytest.raises(ValueError, match="purpose must be"):
        seal.seal("other", b"x")
    with pytest.raises(ValueError, match="at least 16"):
        RunSeal("short", "fake")


def test_the_token_file_is_private_and_not_empty(tmp_path: Path) -> None:
    path = tmp_path / "run" / "run_token"
    token = write_token_file(path)
    assert read_token_file(str(path)) == token and len(token) >= 32
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert write_token_file(path) != token  # a new one each sitting
    assert RunSeal.from_file("", "fake") is None
    os.chmod(path, 0o644)
    with pytest.raises(ValueError, match="chmod 600"):
        read_token_file(str(path))
    empty = tmp_path / "empty"
    empty.write_text("\n")
    os.chmod(empty, 0o600)
    with pytest.raises(ValueError, match="is empty"):
        read_token_file(str(empty))
    with pytest.raises(ValueError, match="cannot read the run token file"):
        read_token_file(str(tmp_path / "missing"))


def test_a_sitting_stream_never_reads_as_a_number_in_a_parameters_file() -> None:
    # rcl's YAML parser read an unquoted 1e5-like id as a double and the node refused its type
    from cea_app.stack.config import new_stream
    from msgs_py.spec import check_stream

    for _ in range(200):
        s = new_stream()
        check_stream(s)
        assert s[0].isalpha() and len(s) == 9
