"""jaxslam.progress: the reusable progress reporter (issue 18 item 7)."""

import io
import re
import time

from jaxslam.progress import Progress, format_seconds


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


# issue 18 item 7
def test_progress_plain_lines_throttled_with_time_left():
    clock, out = Clock(), io.StringIO()
    p = Progress(
        100, label="run", unit="steps", stream=out, tty=False, every=5.0, ticker=False, clock=clock
    )
    p.note("compiling...")
    p.start()
    for k in range(1, 101):
        clock.t = k * 0.5  # 2 steps per second, 50 s in all
        p.update(k)
    p.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "run: compiling..."
    # one line per 5 s of the 50 s (the first after 5 s), the final one included
    assert 9 <= len(lines) - 1 <= 11, lines
    assert all("\r" not in line for line in lines)
    # 2 steps per second: n of 100 steps done leaves (100 - n) / 2 seconds
    for line in [line for line in lines[1:] if "done" not in line]:
        n = int(re.search(r"(\d+)/100 steps", line).group(1))
        left = float(re.search(r"about (\d+) s left", line).group(1))
        assert abs(left - (100 - n) / 2) <= 1, line
    assert lines[-1].startswith("run: 100%") and "done" in lines[-1]


def test_progress_without_time_left_still_shows_phase_done_and_elapsed():
    clock, out = Clock(), io.StringIO()
    p = Progress(
        3, label="fit", unit="stages", stream=out, tty=False, every=5.0, ticker=False, clock=clock
    )
    p.time_left = False
    p.stage("round 1: BFGS", 0)  # phase, then update
    clock.t = 6.0
    p.update(1)
    clock.t = 12.0
    p.update(2)
    p.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "fit: round 1: BFGS,  33%, 1/3 stages, 6 s elapsed", lines
    assert lines[1].startswith("fit: round 1: BFGS,  67%, 2/3 stages, 12 s elapsed")
    assert not any("left" in line for line in lines)
    # the same progress with the estimate on says how long is left
    clock2, out2 = Clock(), io.StringIO()
    q = Progress(3, label="fit", unit="stages", stream=out2, tty=False, every=5.0,
                 ticker=False, clock=clock2)  # fmt: skip
    q.update(0)
    clock2.t = 6.0
    q.update(1)
    assert "left" in out2.getvalue()


# issue 18 item 7
def test_progress_plain_is_silent_for_work_shorter_than_its_interval():
    clock, out = Clock(), io.StringIO()
    p = Progress(10, stream=out, tty=False, every=5.0, ticker=False, clock=clock)
    for k in range(11):
        clock.t = 0.4 * k
        p.update(k)
    p.close()
    assert out.getvalue() == ""


# issue 18 item 7
def test_progress_bar_on_a_terminal_redraws_in_place():
    clock, out = Clock(), io.StringIO()
    p = Progress(10, stream=out, tty=True, every=0.0, ticker=False, clock=clock, width=10)
    p.start()
    clock.t = 3.0
    p.update(3)
    p.note("hello")
    clock.t = 10.0
    p.update(10)
    p.close()
    s = out.getvalue()
    assert "\r[###.......]  30%" in s and "about 7 s left" in s
    assert "\nhello\n" in s  # a note ends the bar's line and is a line of its own
    assert s.endswith("\n") and "[##########] 100%" in s


# issue 18 item 7
def test_progress_ticker_draws_while_the_caller_is_blocked():
    out = io.StringIO()
    with Progress(4, label="run", stream=out, tty=False, every=0.05) as p:
        p.phase("compiling")
        time.sleep(0.5)  # a blocking call: no update from the caller
    lines = out.getvalue().splitlines()
    assert len(lines) >= 3 and all(line.startswith("run: compiling, ") for line in lines[:-1])


def test_progress_disabled_and_formats():
    out = io.StringIO()
    p = Progress(5, stream=out, tty=False, enabled=False)
    p.note("x")
    p.update(3)
    p.close()
    assert out.getvalue() == ""
    assert format_seconds(42) == "42 s"
    assert format_seconds(185) == "3 min 05 s"
    assert format_seconds(3720) == "1 h 02 min"
