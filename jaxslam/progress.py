"""Progress of a long command on stderr: a bar redrawn in place on a terminal, plain lines
otherwise (a log file, a pipe, CI), throttled, with the time left.

    with Progress(total=1000, label="run", unit="steps") as bar:   # a ticker thread redraws
        bar.phase("compiling")      # shown while a blocking call (a compile) runs
        ...
        bar.phase("filtering")
        bar.start()                 # the clock of the time-left estimate starts here
        for done in ...:
            bar.update(done)        # drawn at most every `every` seconds

The ticker redraws every ``every`` seconds even while the caller is blocked (JAX compiles and
runs release the GIL), so a plain-text log gets a line at least every ``PLAIN_EVERY`` seconds.
In plain mode nothing is written during the first ``every`` seconds: a command that ends
sooner prints no progress at all (stderr stays free for its one-line error, if any).

The time left is the elapsed time since :meth:`start` (or the first :meth:`update`) scaled by
the work still to do; it is left out until some work is done. Nothing here touches JAX.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

TTY_EVERY = 0.5  # seconds between redraws of a bar on a terminal
PLAIN_EVERY = 5.0  # seconds between plain lines (well within "a line every 10 s")


def format_seconds(s: float) -> str:
    """``42 s``, ``3 min 05 s``, ``1 h 02 min``."""
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.0f} s"
    m, sec = divmod(int(round(s)), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


class Progress:
    """A throttled progress report of ``total`` units of work on ``stream`` (stderr).

    ``tty`` (default: ``stream.isatty()``) picks the bar; ``every`` overrides the throttle
    (seconds); ``ticker`` (default True) redraws from a background thread between the
    caller's updates (used as a context manager, or between :meth:`open` and :meth:`close`);
    ``enabled=False`` makes every call a no-op; ``clock`` is for tests. Setting the attribute
    ``time_left`` to False leaves the time-left estimate out (units of very unequal work).
    """

    def __init__(
        self,
        total: float,
        label: str = "",
        unit: str = "",
        stream: TextIO | None = None,
        tty: bool | None = None,
        every: float | None = None,
        enabled: bool = True,
        width: int = 30,
        ticker: bool = True,
        clock=time.monotonic,
    ):
        self.total = max(float(total), 0.0)
        self.label = label
        self.unit = unit
        self.stream = sys.stderr if stream is None else stream
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            try:
                tty = bool(isatty and isatty())
            except (OSError, ValueError):
                tty = False
        self.tty = tty
        self.every = (TTY_EVERY if tty else PLAIN_EVERY) if every is None else float(every)
        self.enabled = enabled
        self.width = width
        self.clock = clock
        self.done = 0.0
        self._phase = ""
        self._created = clock()
        self._t0 = None  # start of the time-left clock
        self._done0 = 0.0
        # plain lines wait `every` seconds before the first one; a bar draws at once
        self._last = None if tty else self._created
        self._drawn = False
        self._open_line = False  # a bar is drawn without its newline
        self._lock = threading.RLock()
        self._use_ticker = ticker
        self.time_left = True  # False: no time-left estimate
        self._stop = threading.Event()
        self._thread = None

    # -- public ---------------------------------------------------------------------------------

    def open(self) -> Progress:
        """Start the ticker thread (done by ``with``); the elapsed time and the quiet first
        interval count from here."""
        with self._lock:
            if self._thread is None and not self._drawn:
                self._created = self.clock()
                self._last = None if self.tty else self._created
        if self.enabled and self._use_ticker and self._thread is None:
            self._thread = threading.Thread(target=self._tick, name="progress", daemon=True)
            self._thread.start()
        return self

    def note(self, text: str) -> None:
        """Print one line now (keeping a bar below it)."""
        if not self.enabled:
            return
        with self._lock:
            self._end_line()
            prefix = f"{self.label}: " if self.label else ""
            self._write(f"{prefix}{text}\n")

    def phase(self, text: str) -> None:
        """Name what is going on (``compiling``, ``filtering``); shown in the next drawing."""
        with self._lock:
            self._phase = text

    def stage(self, text: str, done: float) -> None:
        """:meth:`phase` then :meth:`update`: what runs next and the stages done so far (the
        ``phase`` callback of :func:`tuning.noise.fit_noise`)."""
        self.phase(text)
        self.update(done)

    def start(self) -> None:
        """Start (or restart) the clock of the time-left estimate at the current ``done``."""
        with self._lock:
            self._t0 = self.clock()
            self._done0 = self.done

    def update(self, done: float, force: bool = False) -> None:
        """Record ``done`` units; draw if ``every`` seconds passed since the last drawing."""
        with self._lock:
            self.done = min(float(done), self.total) if self.total else float(done)
            if self._t0 is None:
                self.start()
            if self.enabled:
                self._maybe_draw(force)

    def close(self) -> None:
        """Stop the ticker; draw the final state if anything was drawn before; end the line."""
        self._stop_ticker()
        if not self.enabled:
            return
        with self._lock:
            if self._drawn:
                self._draw(self.clock())
            self._end_line()

    def abandon(self) -> None:
        """Stop the ticker and end the line, drawing nothing more (the work failed)."""
        self._stop_ticker()
        with self._lock:
            self._end_line()

    def __enter__(self):
        return self.open()

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abandon()
        return False

    # -- text -----------------------------------------------------------------------------------

    def remaining(self, now: float | None = None) -> float | None:
        """Seconds left at the rate since :meth:`start`; None before any work is done."""
        now = self.clock() if now is None else now
        if self._t0 is None:
            return None
        worked = self.done - self._done0
        if worked <= 0 or self.total <= 0:
            return None
        return (now - self._t0) * (self.total - self.done) / worked

    def text(self, now: float | None = None) -> str:
        """The progress line: phase, percent, done/total, rate and time left."""
        now = self.clock() if now is None else now
        frac = self.done / self.total if self.total else 1.0
        unit = f" {self.unit}" if self.unit else ""
        parts = [f"{100 * frac:3.0f}%", f"{self.done:.0f}/{self.total:.0f}{unit}"]
        if self._phase and self.done < self.total:
            parts.insert(0, self._phase)
        parts.append(f"{format_seconds(now - self._created)} elapsed")
        left = self.remaining(now) if self.time_left else None
        if self.done >= self.total:
            parts.append("done")
        elif left is not None:
            parts.append(f"about {format_seconds(left)} left")
        body = ", ".join(parts)
        prefix = f"{self.label}: " if self.label else ""
        if self.tty:
            filled = int(round(self.width * frac))
            return f"{prefix}[{'#' * filled}{'.' * (self.width - filled)}] {body}"
        return f"{prefix}{body}"

    # -- output ---------------------------------------------------------------------------------

    def _maybe_draw(self, force: bool = False) -> None:
        now = self.clock()
        if force or self._last is None or now - self._last >= self.every:
            self._draw(now)

    def _tick(self) -> None:
        while not self._stop.wait(min(self.every, 1.0) / 2):
            with self._lock:
                if self.enabled:
                    self._maybe_draw()

    def _stop_ticker(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join()
        self._thread = None

    def _draw(self, now: float) -> None:
        self._last = now
        self._drawn = True
        if self.tty:
            self._write("\r" + self.text(now) + "\x1b[K")
            self._open_line = True
        else:
            self._write(self.text(now) + "\n")

    def _end_line(self) -> None:
        if self._open_line:
            self._write("\n")
            self._open_line = False

    def _write(self, s: str) -> None:
        try:
            self.stream.write(s)
            self.stream.flush()
        except (OSError, ValueError, UnicodeError):  # a closed or odd stream: progress is optional
            self.enabled = False
