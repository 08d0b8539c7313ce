"""Each backend's options dataclass: its defaults, its validation, and the command line built on it."""

from __future__ import annotations

import argparse

import pytest

from cea_app.cli import SUMO_FLAGS, add_sumo_args, backend_overrides, continuation_min_phase_s, parse_seeds
from sim_bridge.backends import (
    ENV_NAMES,
    OPTIONS,
    FakeOptions,
    GymOptions,
    HighwayOptions,
    SumoOptions,
    options_for,
)


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="sumo")
    p.add_argument("--episode-steps", type=int, default=None)
    add_sumo_args(p)
    return p.parse_args(list(argv))


def test_every_env_has_its_options_and_real_defaults() -> None:
    assert set(OPTIONS) == set(ENV_NAMES)
    assert options_for("fake") == FakeOptions(episode_steps=20, fail_at_step=None)
    assert options_for("highway").episode_steps == 100  # the paper's duration
    assert options_for("pendulum") == GymOptions(episode_steps=None)  # gymnasium's own limit
    s = options_for("sumo")
    assert isinstance(s, SumoOptions)
    assert (s.begin, s.seconds, s.min_phase, s.max_green_s, s.max_red_s) == (None,) * 5


def test_an_option_another_env_takes_is_named_with_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="--env highway takes no option 'reward'; its options: episode_steps"):
        options_for("highway", {"reward": "halting"})
    with pytest.raises(ValueError, match="unknown env 'nope'; valid: fake"):
        options_for("nope")
    with pytest.raises(ValueError, match="takes SumoOptions, got HighwayOptions"):
        options_for("sumo", HighwayOptions())


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"begin": -1}, "begin must be >= 0 s \\(leave it out for the scenario's start\\)"),
        ({"seconds": 0}, "seconds must be a positive multiple of 5"),
        ({"min_phase": 0}, "min_phase must be >= 1 s \\(leave it out for yellow \\+ min green\\)"),
        ({"max_green_s": 0}, "max_green_s must be >= 1 s \\(leave it out for no limit\\)"),
        ({"episode_steps": 0}, "episode_steps must be >= 1"),
        ({"net": "a.net.xml"}, "needs both net and route"),
    ],
)
def test_sumo_options_refuse_the_old_sentinels_with_the_fix(options: dict[str, int | str], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        options_for("sumo", options)


def test_none_in_overrides_means_the_default() -> None:
    assert options_for("fake", {"episode_steps": None}).episode_steps == 20  # type: ignore[union-attr]


def test_sumo_flags_come_from_the_dataclass() -> None:
    assert backend_overrides(_args("--preset", "sumo-rl")) == {}  # sumo-rl's task: every default is SumoOptions'
    args = _args("--preset", "sumo-rl", "--min-phase-s", "20", "--traci", "--begin", "0", "--episode-steps", "40")
    assert backend_overrides(args) == {"min_phase": 20, "use_libsumo": False, "begin": 0, "episode_steps": 40}
    assert options_for("sumo", backend_overrides(args)).begin == 0  # type: ignore[union-attr]
    help_text = argparse.ArgumentParser()
    add_sumo_args(help_text)
    text = help_text.format_help()
    assert "Simulated second each episode starts at" in text  # the field's docstring
    assert "(default diff-waiting-time)" in text
    assert set(SUMO_FLAGS) <= {f for f in SumoOptions.__dataclass_fields__}


def test_a_sumo_flag_for_another_env_is_an_error() -> None:
    with pytest.raises(ValueError, match="--reward is a SUMO flag; --env highway takes --episode-steps only"):
        backend_overrides(_args("--env", "highway", "--reward", "halting"))
    assert backend_overrides(_args("--env", "highway", "--episode-steps", "5")) == {"episode_steps": 5}


def test_seeds_are_ranges_lists_or_both_in_order() -> None:
    assert parse_seeds("3-5") == [3, 4, 5]
    assert parse_seeds("42, 43") == [42, 43]
    assert parse_seeds("30000-30001,30100-30101,7") == [30000, 30001, 30100, 30101, 7]
    for bad in ("", "a-b", "1-", "-3", "1;2"):
        with pytest.raises(ValueError, match="--seeds must look like 1-7, 42,43 or both"):
            parse_seeds(bad)


def test_the_rollouts_continuation_keeps_the_tasks_minimum_phase_unless_told() -> None:
    def ns(value: float | None = None) -> argparse.Namespace:
        return argparse.Namespace(continuation_min_phase_s=value)

    assert continuation_min_phase_s(ns(), {}) == 20.0  # longest-queue's own
    assert continuation_min_phase_s(ns(), {"min_phase": 15}) == 15.0
    assert continuation_min_phase_s(ns(25.0), {"min_phase": 15}) == 25.0
    with pytest.raises(ValueError, match="must be > 0 s"):
        continuation_min_phase_s(ns(-1.0), {})
