"""KeyedLog: levels reach their logger method, a throttle key logs at most once a second."""

from node_common.logs import KeyedLog


class Logger:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, m: str) -> None:
        self.lines.append(("info", m))

    def warning(self, m: str) -> None:
        self.lines.append(("warning", m))

    def error(self, m: str) -> None:
        self.lines.append(("error", m))


def test_levels_and_throttling() -> None:
    t = [0.0]
    logger = Logger()
    log = KeyedLog(logger, now=lambda: t[0])
    log("error", "e")
    log("warning", "w1", throttle="k")
    log("warning", "w2", throttle="k")  # within the second: dropped
    t[0] = 1.0
    log("warning", "w3", throttle="k")
    log("info", "i", throttle="other")
    assert logger.lines == [("error", "e"), ("warning", "w1"), ("warning", "w3"), ("info", "i")]
