"""Whitespace-separated numeric text files of the real datasets (MRCLAM ``.dat``, St Pere
``.log``): comment lines skipped, every data line checked, errors naming file and line."""

from __future__ import annotations

import math
from collections.abc import Collection
from pathlib import Path

import numpy as np

from jaxslam.logs import LogFormatError


def read_table(
    path: Path,
    columns: Collection[int],
    comments: tuple[str, ...] = ("#", "%"),
    what: str = "",
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of a whitespace-separated numeric file and the 1-based line number of each.

    Lines that are blank or start with a comment prefix are skipped. Every other line must
    hold one of the counts in ``columns`` of numbers that ``float()`` accepts; anything else
    raises :class:`LogFormatError` naming the file and line. Bytes are read as Latin-1, which
    maps every byte to a character, so a non-UTF-8 header (St Pere's DGPS) is no error, and a
    stray byte in a data line is reported as a bad number.

    Returns ``(data (rows, ncols), line_numbers (rows,))``; all rows share the width of the
    first data line.
    """
    if not path.is_file():
        raise LogFormatError(path, f"required file is missing{what}")
    rows: list[list[float]] = []
    lines: list[int] = []
    width = None
    with open(path, encoding="latin-1", newline=None) as f:
        for number, line in enumerate(f, start=1):
            text = line.strip()
            if not text or text.startswith(comments):
                continue
            cells = text.split()
            if width is None:
                if len(cells) not in columns:
                    expected = " or ".join(map(str, sorted(columns)))
                    raise LogFormatError(
                        path, f"expected {expected} columns, got {len(cells)}", number
                    )
                width = len(cells)
            elif len(cells) != width:
                raise LogFormatError(
                    path,
                    f"expected {width} columns like the lines before, got {len(cells)}"
                    + (" (truncated line?)" if len(cells) < width else ""),
                    number,
                )
            try:
                values = [float(c) for c in cells]
            except ValueError:
                bad = next(k for k, c in enumerate(cells) if not _is_float(c))
                raise LogFormatError(
                    path, f"column {bad + 1}: not a number: {cells[bad][:30]!r}", number
                ) from None
            if not all(math.isfinite(v) for v in values):
                bad = next(k for k, v in enumerate(values) if not math.isfinite(v))
                raise LogFormatError(path, f"column {bad + 1}: not finite: {cells[bad]}", number)
            rows.append(values)
            lines.append(number)
    if not rows:
        raise LogFormatError(path, "no data lines")
    return np.asarray(rows, dtype=np.float64), np.asarray(lines, dtype=np.int64)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_time(path: Path, t: np.ndarray, lines: np.ndarray) -> None:
    """Time stamps must not go backwards (equal stamps are allowed)."""
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise LogFormatError(
            path,
            f"time goes backwards: {t[k]!r} after {t[k - 1]!r} (line {int(lines[k - 1])})",
            int(lines[k]),
        )


def rate_hz(t: np.ndarray) -> float:
    """Median sample rate of a time column (0 for fewer than two distinct stamps)."""
    dt = np.diff(t)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if dt.size else 0.0
