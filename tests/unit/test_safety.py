"""The signal-logic unit: no sequence of requested phases breaks min green, max green or the
longest-red guarantee (hypothesis), and every override is counted."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_bridge.safety import SafetyConfig, SignalSafety


def run(cfg: SafetyConfig, requests: list[int], calls: list[list[bool]] | None = None) -> list[int]:
    unit = SignalSafety(cfg)
    shown = []
    for i, r in enumerate(requests):
        p = unit.decide(r % cfg.n_phases)
        unit.advance(p, calls[i] if calls else None)
        shown.append(p)
    return shown


def runs(shown: list[int]) -> list[tuple[int, int]]:
    """(phase, decisions) of each stretch of one phase."""
    out: list[tuple[int, int]] = []
    for p in shown:
        if out and out[-1][0] == p:
            out[-1] = (p, out[-1][1] + 1)
        else:
            out.append((p, 1))
    return out


def least(n: int, ming: float, y: float, d: float, green_extra: float, red_extra: float) -> SafetyConfig:
    """The tightest rules SafetyConfig accepts for these times, loosened by the extras."""
    shortest = d * max(1, -(-(y + ming) // d))
    return SafetyConfig(
        min_green_s=ming,
        max_green_s=y + ming + d + green_extra,
        max_red_s=(n - 1) * shortest + d + red_extra,
        yellow_s=y,
        decision_s=d,
        n_phases=n,
    )


configs = st.builds(
    least,
    st.integers(2, 5),
    st.sampled_from([0.0, 3.0, 5.0, 8.0, 13.0, 18.0]),
    st.sampled_from([0.0, 2.0, 3.0, 4.0]),
    st.sampled_from([1.0, 2.0, 5.0, 10.0]),
    st.sampled_from([0.0, 5.0, 20.0, 40.0]),
    st.sampled_from([0.0, 3.0, 10.0, 60.0]),
)


@settings(max_examples=500, deadline=None)
@given(configs, st.lists(st.tuples(st.integers(0, 4), st.lists(st.booleans(), min_size=5, max_size=5)), min_size=1))
def test_no_request_sequence_breaks_the_rules(cfg: SafetyConfig, steps: list[tuple[int, list[bool]]]) -> None:
    requests, calls = [r for r, _ in steps], [c[: cfg.n_phases] for _, c in steps]
    shown = run(cfg, requests, calls)
    stretches = runs(shown)
    for i, (p, k) in enumerate(stretches):
        first = i == 0 and p == 0  # the phase the episode starts in: green from the start
        shown_s = k * cfg.decision_s + (cfg.yellow_s if first else 0.0)
        green_s = shown_s - cfg.yellow_s
        if i < len(stretches) - 1:  # a green that ended: at least min green
            assert green_s >= cfg.min_green_s, (i, stretches)
        assert shown_s <= cfg.max_green_s, (i, stretches)
    for q in range(cfg.n_phases):  # the longest wait of each phase for its green, while called
        wait = longest = 0.0
        for p, called in zip(shown, calls):
            wait = wait + cfg.decision_s if p != q and called[q] else 0.0
            longest = max(longest, wait)
        assert longest <= cfg.max_red_s, (q, shown)
    assert run(cfg, requests) == run(cfg, requests, [[True] * cfg.n_phases] * len(requests))


@given(st.lists(st.integers(0, 1), min_size=1, max_size=100))
def test_without_limits_only_min_green_overrides(requests: list[int]) -> None:
    cfg = SafetyConfig(min_green_s=8.0, n_phases=2)
    unit = SignalSafety(cfg)
    for r in requests:
        unit.advance(unit.decide(r))
    assert unit.overrides["max_green"] == 0 and unit.overrides["max_red"] == 0


def test_each_rule_overrides_and_counts() -> None:
    cfg = SafetyConfig(min_green_s=8.0, max_green_s=30.0, n_phases=2)
    unit = SignalSafety(cfg)
    assert unit.decide(1) == 0 and unit.overrides["min_green"] == 1  # green 0 s < 8 s
    unit.advance(0)
    unit.advance(unit.decide(0))  # green 10 s now
    assert unit.decide(1) == 1 and unit.overrides["min_green"] == 1  # allowed
    phases = []
    for _ in range(7):  # the controller holds phase 1 for ever
        p = unit.decide(1)
        unit.advance(p)
        phases.append(p)
    assert phases == [1] * 6 + [0] and unit.overrides["max_green"] == 1  # 6 x 5 s = 30 s shown, then ended
    cfg = SafetyConfig(min_green_s=5.0, max_red_s=25.0, n_phases=3)
    unit = SignalSafety(cfg)
    shown = []
    for _ in range(12):  # the controller only ever asks for phase 0
        p = unit.decide(0)
        unit.advance(p)
        shown.append(p)
    # phase 0 as long as the others can still be served in time, then each for its shortest phase
    # (yellow 2 + green 5 -> 10 s on the 5 s grid): no phase waits more than 25 s
    assert shown == [0, 0, 0, 1, 1, 2, 2, 0, 0, 0, 1, 1]
    assert unit.overrides == {"min_green": 3, "max_green": 0, "max_red": 3}


@pytest.mark.parametrize(
    "kw,needle",
    [
        ({"max_green_s": 10.0, "min_green_s": 5.0}, "max_green_s"),
        ({"max_red_s": 10.0, "n_phases": 4}, "max_red_s"),
        ({"decision_s": 0.0}, "decision_s > 0"),
    ],
)
def test_rules_that_cannot_be_kept_are_refused(kw: dict, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        SafetyConfig(**kw)
