"""cea-evaluate --policy: a factory of the user's own, loaded from a file or a module."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cea_app.evaluate import load_policy
from msgs_py.spec import EnvSpec

SPEC = EnvSpec(env="sumo", obs_labels=("a", "b"), action_kind="discrete", action_n=4)


def test_a_factory_in_a_file_gets_the_spec_and_its_argument(tmp_path: Path) -> None:
    (tmp_path / "mine.py").write_text(
        "import numpy as np\ndef make(spec, arg):\n    return lambda obs: np.int64(int(arg) % spec.action_n)\n"
    )
    act = load_policy(f"{tmp_path / 'mine.py'}:make", SPEC, "6")
    assert act(np.zeros(2)).tolist() == [2.0]  # a discrete action comes back as [index]


@pytest.mark.parametrize(
    ("target", "says"),
    [
        ("nocolon", "want FILE.py:NAME"),
        ("/nowhere/x.py:make", "no such file"),
        ("json:nothing_here", "AttributeError"),
        ("json:dumps", "dumps(spec, arg) failed: TypeError"),  # EnvSpec is no JSON
        ("FILE:three", "three(spec, arg) returned int, not a callable"),
    ],
)
def test_a_target_that_is_no_policy_factory_is_one_line_naming_it(tmp_path: Path, target: str, says: str) -> None:
    (tmp_path / "bad.py").write_text("def three(spec, arg):\n    return 3\n")
    target = target.replace("FILE", str(tmp_path / "bad.py"))
    with pytest.raises(ValueError, match="^--policy ") as exc:
        load_policy(target, SPEC)
    assert says in str(exc.value) and "\n" not in str(exc.value)
