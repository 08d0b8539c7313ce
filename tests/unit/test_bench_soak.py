"""bench_soak's memory figures: growth over the training steps after warm-up only."""

from benchmarks.bench_soak import summarise


def test_growth_is_read_after_warm_up_and_before_the_end() -> None:
    kib = 1024
    samples = [(0.0, 0, 100 * kib), (1.0, 10, 400 * kib), (2.0, 30, 500 * kib), (3.0, 60, 510 * kib)]
    samples += [(4.0, 99, 505 * kib), (5.0, 100, 900 * kib)]  # the last: after training (an evaluation)
    got = summarise(samples, steps=100, warmup_share=0.25)
    assert got is not None
    assert got["rss_warm_mib"] == 500.0 and got["rss_max_training_mib"] == 510.0 and got["growth"] == 0.02
    assert got["rss_max_after_training_mib"] == 900.0
    assert summarise(samples[:3], steps=100, warmup_share=0.25) is None  # one sample after warm-up
