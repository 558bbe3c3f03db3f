"""Argument types with ranges for every command line parser (``jaxslam`` and its plugins),
their parser and help formatter, and :class:`CliError` (a one-line error of a command).

A value outside its range, not finite, or not a number is an argparse error: one line on
stderr naming the option, exit status 2, never a traceback.

Seeds (:data:`SEED`) lie in ``0 .. 2**31 - 1``: ``jax.random.key`` keeps 32 bits of a seed
(above ``2**32`` it silently wraps without x64), and ``jaxslam montecarlo`` passes the seed as
an int32 into its compiled program, so one range that every command can hold exactly.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys

MAX_INT = 2**31 - 1
MAX_SEED = 2**31 - 1


class CliError(Exception):
    """Bad input to a command: ``jaxslam: error: <message>`` on stderr, exit status 2."""


def _show(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def bounded(kind=int, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False):
    """An argparse ``type``: ``kind`` (``int`` or ``float``) in ``[lo, hi]`` (``None``: no
    bound; ``lo_open`` / ``hi_open``: the bound itself is excluded); floats must be finite."""

    def parse(text: str):
        try:
            value = kind(text)
        except (TypeError, ValueError, OverflowError):
            word = "an integer" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"{text!r} is not {word}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        low_bad = lo is not None and (value <= lo if lo_open else value < lo)
        high_bad = hi is not None and (value >= hi if hi_open else value > hi)
        if low_bad or high_bad:
            raise argparse.ArgumentTypeError(f"{text} is outside {describe()}")
        return value

    def describe() -> str:
        if lo is not None and hi is not None:
            left, right = "(" if lo_open else "[", ")" if hi_open else "]"
            return f"{left}{_show(lo)}, {_show(hi)}{right}"
        if lo is not None:
            return f"{'>' if lo_open else '>='} {_show(lo)}"
        if hi is not None:
            return f"{'<' if hi_open else '<='} {_show(hi)}"
        return "the finite numbers"

    parse.__name__ = kind.__name__  # argparse names the type in "invalid <name> value"
    return parse


def finite_float(lo=None, hi=None, **kw):
    """A finite float in ``[lo, hi]`` (see :func:`bounded`)."""
    return bounded(float, lo, hi, **kw)


def count(lo: int = 1, hi: int = MAX_INT):
    """An integer in ``[lo, hi]`` (a number of missions, steps, devices...)."""
    return bounded(int, lo, hi)


SEED = bounded(int, 0, MAX_SEED)


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``PROG: error: ...; see PROG --help``),
    exit status 2; its sub-command parsers are of the same class."""

    def error(self, message):
        """Exit 2 with the message on one line, pointing to ``--help``."""
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends in ``(default: X)`` when it has a default (not for flags and
    not for a ``None`` default, whose meaning the help text says); a description or epilog
    with line breaks of its own (run's config defaults) keeps its layout, others are wrapped."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action):
        text = action.help or ""
        if (
            "%(default)" not in text
            and action.default is not None
            and action.default is not argparse.SUPPRESS
            and action.nargs != 0  # store_true / store_false flags
            and (action.option_strings or action.nargs in (argparse.OPTIONAL, "*"))
        ):
            text += " (default: %(default)s)"
        return text


# Warnings of the commands go through logging to stderr (stdout carries the results).
logger = logging.getLogger("jaxslam")


class _StderrHandler(logging.Handler):
    """Writes ``jaxslam: <level>: <message>`` to the sys.stderr of the moment (not the one at
    set-up)."""

    def emit(self, record):
        try:
            text = f"jaxslam: {record.levelname.lower()}: {record.getMessage()}"
            print(text, file=sys.stderr, flush=True)
        except Exception:  # noqa: BLE001 - logging must not fail the command
            self.handleError(record)


def setup_logging() -> None:
    """Send the package's log messages to stderr, one plain line each (once per process)."""
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        logger.addHandler(_StderrHandler())
        logger.setLevel(logging.INFO)
        logger.propagate = False


def show_warning(message, category, filename, lineno, file=None, line=None):
    """A ``warnings.showwarning`` for the commands: a deprecated config key (and any other
    warning raised while a command runs) as one line on stderr, ``jaxslam: warning: ...``."""
    logger.warning("%s", message)
