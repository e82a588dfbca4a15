"""The job's progress on a non-TTY: one line per interval and one at the end, not a bar."""

from __future__ import annotations

import logging

from dms_ray.generate.progress import Progress


def test_a_non_tty_gets_one_line_per_interval_and_a_final_one(caplog):
    now = [0.0]
    with caplog.at_level(logging.INFO, logger="dms_ray.progress"):
        p = Progress(100, "generate", tty=False, interval=10.0, clock=lambda: now[0])
        for _ in range(100):  # a sample every 0.5 s: 50 s in all
            now[0] += 0.5
            p.update()
        p.close()
        short = Progress(3, "generate", tty=False, interval=10.0, clock=lambda: now[0])
        now[0] += 1.0
        short.update(2)  # ends before its first interval: one line, at the end
        short.close()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 5 + 1  # at 10, 20, 30, 40 s, at 50 s (the end, not twice); the short one
    assert lines[0] == "generate: 20/100 samples (20 %), 2.00 samples/s, about 40 s left"
    assert lines[4] == "generate: 100/100 samples (100 %), 2.00 samples/s"
    assert lines[5] == "generate: 2/3 samples (67 %), 2.00 samples/s, about 0 s left"
    assert all("\r" not in line for line in lines)


def test_a_disabled_progress_says_nothing(caplog):
    with caplog.at_level(logging.INFO, logger="dms_ray.progress"):
        p = Progress(3, "generate", tty=False, enabled=False, interval=0.0)
        p.update(3)
        p.close()
    assert not caplog.records
