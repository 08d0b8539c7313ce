"""bench_update times both optimisers on identical learners and refuses bad sizes with one line."""

import json

import pytest

from benchmarks.bench_update import main


@pytest.mark.parametrize("argv", [["--algo", "rdqn"], ["--algo", "ddpg", "--obs", "3", "--box", "1"]])
def test_prints_both_timings(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    tiny = ["--batch", "8", "--hidden", "8", "--buffer", "40", "--steps", "2", "--rounds", "2"]
    assert main(argv + tiny) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["flat_adam_ms_median"] > 0 and out["torch_adam_ms_median"] > 0
    assert out["algo"] == argv[1]


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--batch", "0"], ">= 1"),
        (["--actions", "0"], ">= 1"),
        (["--algo", "sac", "--box", "-1"], "--box >= 0"),
        (["--buffer", "10"], "--buffer must be >= --batch"),
        (["--algo", "ddpg"], "--box"),
        (["--box", "2"], "rdqn takes --actions"),
    ],
)
def test_bad_arguments_get_one_line(argv: list[str], says: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and err.count("\n") == 1


def test_an_unknown_algo_gets_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--algo", "dqn"])
    assert exc.value.code == 2 and capsys.readouterr().err.count("\n") == 1
