"""Reading and writing mission logs (one directory of CSV files plus ``mission.json``).

The format is described in ``docs/log-format.md``. In short, a mission directory holds

* ``mission.json`` (required): ``name``, ``initial_pose`` and free-form metadata;
* ``imu.csv`` (required, >= 1 row): ``t,ax,ay,wz``;
* ``compass.csv``, ``dvl.csv``, ``sonar.csv`` (optional sensor streams);
* ``fixes.csv`` (optional position fixes: GPS at the surface, USBL): ``t,x,y,std``;
* ``groundtruth.csv``, ``landmarks.csv``, ``loops_gt.csv`` (optional truth, for scoring only).

Every violation of the format raises :class:`LogFormatError` with a one-line message of the form
``'<file path>: row <n>: <problem>'`` (``row`` is the 1-based physical line number in the file,
header = row 1), or ``'<file path>: <problem>'`` when no single row is to blame.

Reading is fast: each CSV is parsed in one ``np.loadtxt`` call (C parser, same float syntax and
rounding as Python's ``float()``). Only when that fails is the file re-scanned row by row with
``float()`` to name the offending row and column (or to accept what ``float()`` accepts but the C
parser does not, e.g. ``1_000`` or whitespace-only lines). Validity checks on whole columns
(finite, non-decreasing time; integral ids) are vectorised.

This module uses numpy and the standard library only.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
import warnings
import zipfile
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxslam.outputs import atomic_directory, write_text_atomic  # noqa: F401

__all__ = [
    "FILES",
    "LogFormatError",
    "MissionLog",
    "read_csv_table",
    "read_log",
    "write_log",
]

# Largest magnitude at which every integer is exactly representable as float64.
_MAX_EXACT_INT = 2**53

# The true sensor errors a simulated log's groundtruth.csv may hold (optional columns, for
# scoring the bias states; jaxslam.contracts.BIAS_STATES less the constant misalignment).
BIAS_TRUTH = ("gyro_bias", "compass_bias", "dvl_scale")

# field name -> (file name, required columns, optional columns)
FILES: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "imu": ("imu.csv", ("t", "ax", "ay", "wz"), ()),
    "compass": ("compass.csv", ("t", "heading"), ()),
    "dvl": ("dvl.csv", ("t", "vx", "vy"), ()),
    "sonar": ("sonar.csv", ("t", "range", "bearing"), ("landmark_id",)),
    "fixes": ("fixes.csv", ("t", "x", "y", "std"), ()),
    "groundtruth": ("groundtruth.csv", ("t", "x", "y", "heading"), ("vx", "vy", *BIAS_TRUTH)),
    "landmarks": ("landmarks.csv", ("id", "x", "y"), ()),
    "loops_gt": ("loops_gt.csv", ("start", "end"), ()),
}
_INT_COLUMNS = ("id", "landmark_id")
_TIME_COLUMN = "t"
_MISSION_FILE = "mission.json"
# Longest line (bytes) of a CSV file or mission.json: a longer one (a file without line
# breaks, say) is an error naming its row, found in one streaming pass of MAX_LINE_BYTES reads,
# before a parser could hold it in memory.
MAX_LINE_BYTES = 64 * 1024
# mission.json 'initial_pose_std' entries and fixes.csv 'std' lie in this range, as the config's
# filter.initial_std does (jaxslam.config._MIN_STD, _MAX_STD): outside it, squares underflow
# to 0 or overflow the covariance.
_MIN_STD, _MAX_STD = 1e-9, 1e3
_MAX_MISSION_BYTES = 16 * 2**20  # mission.json is metadata: a bigger one is refused unread


class LogFormatError(ValueError):
    """One-line message: '<file path>: row <n>: <problem>' (or '<file path>: <problem>' when no
    row applies).

    Attributes ``path`` (str), ``row`` (int or None) and ``problem`` (str) hold the parts.
    """

    def __init__(self, path: str | os.PathLike, problem: str, row: int | None = None):
        self.path = str(path)
        self.row = row
        self.problem = " ".join(str(problem).split())  # guarantee a single line
        where = self.path if row is None else f"{self.path}: row {row}"
        super().__init__(f"{where}: {self.problem}")

    def __reduce__(self):
        return (type(self), (self.path, self.problem, self.row))


@dataclass(frozen=True, eq=False)
class MissionLog:
    """An in-memory mission log. Arrays are 1-D; float columns are float64, ids int64.

    ``compass``, ``dvl``, ``sonar``, ``fixes``, ``groundtruth``, ``landmarks`` and ``loops_gt``
    are ``None`` when the file is absent and hold zero-length arrays when the file has only a
    header (``fixes`` is a keyword: it came after the others).
    (``eq=False``: dicts of arrays have no meaningful ``==``; instances hash by identity.)
    """

    name: str
    meta: dict  # the whole mission.json content
    initial_pose: np.ndarray  # (3,) x, y, heading
    imu: dict[str, np.ndarray]  # 't', 'ax', 'ay', 'wz'
    compass: dict | None  # 't', 'heading'
    dvl: dict | None  # 't', 'vx', 'vy'
    sonar: dict | None  # 't', 'range', 'bearing' (+ 'landmark_id' int64 if present)
    groundtruth: dict | None  # 't', 'x', 'y', 'heading' (+ 'vx', 'vy', BIAS_TRUTH if present)
    landmarks: dict | None  # 'id' (int64), 'x', 'y'
    loops_gt: dict | None  # 'start', 'end'
    path: Path | None = None
    fixes: dict | None = None  # 't', 'x', 'y', 'std' (position fixes, log's metric frame)


# --------------------------------------------------------------------------------------------
# CSV reading
# --------------------------------------------------------------------------------------------


def _short(text: str, limit: int = 40) -> str:
    """repr() of a cell, truncated, for error messages (repr escapes newlines)."""
    r = repr(text)
    return r if len(r) <= limit else r[: limit - 4] + "...'"


def _not_regular(path: Path) -> str | None:
    """Why ``path`` cannot be read as a regular file, or None if it is one; ``"missing"`` when
    nothing (not even a dangling link) is there. Uses stat only: never opens the path, so a
    FIFO cannot block the reader."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        try:
            os.lstat(path)
        except FileNotFoundError:
            return "missing"
        return "is a dangling symbolic link (its target does not exist)"
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "is a symbolic link loop"
        if exc.errno == errno.ENAMETOOLONG:
            return "file name too long"
        raise
    if stat.S_ISREG(st.st_mode):
        return None
    kinds = (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISSOCK, "a socket"),
        (stat.S_ISCHR, "a device"),
        (stat.S_ISBLK, "a device"),
    )
    kind = next((k for test, k in kinds if test(st.st_mode)), "not a plain file")
    return f"is not a regular file ({kind})"


def _check_line_lengths(path: Path) -> None:
    """Refuse a line longer than :data:`MAX_LINE_BYTES` (``\\n``, ``\\r\\n`` or ``\\r``
    ends a line), naming its row; reads the file once in blocks of that size (bounded memory).

    A line that lies inside one block is shorter than a block, so only lines across block
    boundaries need a check: their length is the run since the last line break."""
    limit = MAX_LINE_BYTES
    run = 0  # bytes since the last line break
    offset = 0  # bytes read before this block
    with open(path, "rb") as f:
        while block := f.read(limit):
            ends = [i for i in (block.find(b"\n"), block.find(b"\r")) if i >= 0]
            if not ends:
                run += len(block)
                if run > limit:
                    _line_too_long(path, offset + len(block) - run)
            else:
                if run + min(ends) > limit:
                    _line_too_long(path, offset - run)
                run = len(block) - 1 - max(block.rfind(b"\n"), block.rfind(b"\r"))
            offset += len(block)


def _line_too_long(path: Path, start: int) -> None:
    """Raise for the line that starts at byte ``start`` (its row: line breaks before it)."""
    rows, prev_cr, left = 1, False, start
    with open(path, "rb") as f:
        while left > 0 and (block := f.read(min(left, 1 << 20))):
            left -= len(block)
            # \r\n is one break: count \n, plus \r not followed by \n
            rows += block.count(b"\n") + block.count(b"\r") - block.count(b"\r\n")
            if prev_cr and block.startswith(b"\n"):
                rows -= 1
            prev_cr = block.endswith(b"\r")
    raise LogFormatError(
        path,
        f"line longer than {MAX_LINE_BYTES} bytes (a file without line breaks?); "
        "not a valid mission log file",
        rows,
    )


class _Fallback(Exception):
    """Internal: the fast path cannot handle this file; re-scan it row by row."""


def _check_header(
    path: Path, line: str, row: int, required: Sequence[str], optional: Sequence[str]
) -> list[str]:
    names = [c.strip() for c in line.split(",")]
    allowed = list(required) + [c for c in optional if c not in required]
    seen: set[str] = set()
    for k, name in enumerate(names, start=1):
        if not name:
            raise LogFormatError(path, f"header: empty column name (column {k})", row)
        if name in seen:
            raise LogFormatError(path, f"header: duplicate column {_short(name)}", row)
        seen.add(name)
        if name not in allowed:
            raise LogFormatError(
                path,
                f"header: unknown column {_short(name)} (allowed: {', '.join(allowed)})",
                row,
            )
    for name in required:
        if name not in seen:
            raise LogFormatError(path, f"header: missing required column '{name}'", row)
    return names


def _fast_header(path: Path) -> tuple[str, int]:
    """Return (header line, its row number) reading only the head of the file.

    Raises UnicodeDecodeError (caller falls back) or LogFormatError for an empty file.
    """
    with open(path, encoding="utf-8", newline=None) as f:
        for row, line in enumerate(f, start=1):
            if row == 1:
                line = line.removeprefix("\ufeff")
            if line.strip():
                return line, row
    raise LogFormatError(path, "empty file (no header row)")


def _fast_body(path: Path, header_row: int, ncols: int) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data"
            data = np.loadtxt(
                path,
                delimiter=",",
                dtype=np.float64,
                comments=None,
                skiprows=header_row,
                ndmin=2,
                encoding="utf-8",
            )
    except MemoryError:
        raise  # the slow scan would need more
    except Exception as exc:  # any parse/decoding problem: let the slow scan explain it
        raise _Fallback from exc
    if data.size == 0:
        return np.empty((0, ncols), dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != ncols:
        raise _Fallback
    return data


def _fast_rows(path: Path, header_row: int, n: int) -> np.ndarray:
    """Row numbers of the n data rows (the non-blank lines after the header)."""
    rows = np.empty(n, dtype=np.int64)
    k = 0
    with open(path, encoding="utf-8", newline=None) as f:
        for row, line in enumerate(f, start=1):
            if row > header_row and line.strip():
                rows[k] = row
                k += 1
                if k == n:
                    break
    return rows


def _split_lines(text: str) -> list[str]:
    # Universal newlines (\n, \r\n, \r), exactly as the fast path (text-mode files) sees them.
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _slow_scan(
    path: Path, required: Sequence[str], optional: Sequence[str]
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Full row-by-row validation with Python float(); names the first offending row."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        before = raw[: exc.start].replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        bad = raw[exc.start]
        raise LogFormatError(
            path,
            f"invalid UTF-8 byte 0x{bad:02x} (the file must be UTF-8 text)",
            before.count(b"\n") + 1,
        ) from None
    lines = _split_lines(text.removeprefix("\ufeff"))
    header_idx = next((i for i, line in enumerate(lines) if line.strip()), None)
    if header_idx is None:
        raise LogFormatError(path, "empty file (no header row)")
    names = _check_header(path, lines[header_idx], header_idx + 1, required, optional)
    ncols = len(names)
    values: list[float] = []
    rows: list[int] = []
    extend = values.extend
    for i in range(header_idx + 1, len(lines)):
        line = lines[i]
        if not line.strip():
            continue
        cells = line.split(",")
        if len(cells) != ncols:
            raise LogFormatError(
                path, f"expected {ncols} cells ({', '.join(names)}), got {len(cells)}", i + 1
            )
        try:
            extend(map(float, cells))
        except ValueError:
            for name, cell in zip(names, cells, strict=True):
                try:
                    float(cell)
                except ValueError:
                    raise LogFormatError(
                        path, f"column '{name}': not a number: {_short(cell.strip())}", i + 1
                    ) from None
            raise  # pragma: no cover - unreachable: some cell failed above
        rows.append(i + 1)
    data = np.array(values, dtype=np.float64).reshape(len(rows), ncols)
    return names, data, np.array(rows, dtype=np.int64)


def read_csv_table(
    path: str | os.PathLike,
    required: Sequence[str],
    optional: Sequence[str] = (),
    *,
    time_column: str | None = _TIME_COLUMN,
    int_columns: Collection[str] = _INT_COLUMNS,
    min_rows: int = 0,
) -> dict[str, np.ndarray]:
    """Read and validate one CSV table of the log format.

    Args:
      path: the CSV file (UTF-8, optional BOM, header row, ``,`` separated, any newline style).
      required: columns that must be in the header.
      optional: columns that may be in the header; any other column is an error.
      time_column: if this column is present it must be finite and non-decreasing.
      int_columns: columns (if present) whose values must be integers (|v| <= 2**53); they are
        returned as int64.
      min_rows: minimum number of data rows.

    Returns:
      ``{column: 1-D array}`` for every column in the header (float64, or int64 for
      ``int_columns``), all of the same length, in header order. Blank lines are ignored.

    Raises:
      LogFormatError: with a one-line message naming the file, the row and the problem.
    """
    path = Path(path)
    why = _not_regular(path)
    if why is not None:
        raise LogFormatError(path, "file not found" if why == "missing" else why)
    _check_line_lengths(path)

    try:
        try:
            header, header_row = _fast_header(path)
            names = _check_header(path, header, header_row, required, optional)
            data = _fast_body(path, header_row, len(names))
            rows: np.ndarray | None = None
        except (UnicodeDecodeError, _Fallback):
            names, data, rows = _slow_scan(path, required, optional)
    except MemoryError:
        size = os.stat(path).st_size
        raise LogFormatError(path, f"out of memory reading this file ({size} bytes)") from None

    def row_of(i: int) -> int:
        nonlocal rows
        if rows is None:
            rows = _fast_rows(path, header_row, data.shape[0])
        return int(rows[i])

    n = data.shape[0]
    if n < min_rows:
        raise LogFormatError(path, f"{n} data rows, at least {min_rows} required")

    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(names):
        col = np.ascontiguousarray(data[:, j])
        if name == time_column:
            _check_time(path, name, col, row_of)
        if name in int_columns:
            col = _int_column(path, name, col, row_of)
        out[name] = col
    return out


def _check_time(path: Path, name: str, col: np.ndarray, row_of) -> None:
    """A time column must be finite and non-decreasing (error naming the row otherwise)."""
    bad = ~np.isfinite(col)
    if bad.any():
        i = int(np.argmax(bad))
        raise LogFormatError(
            path, f"column '{name}': time must be finite, got {float(col[i])!r}", row_of(i)
        )
    back = np.diff(col) < 0
    if back.any():
        i = int(np.argmax(back)) + 1
        now, prev = float(col[i]), float(col[i - 1])
        raise LogFormatError(
            path,
            f"column '{name}': time goes backwards: {now!r} after {prev!r} (row {row_of(i - 1)})",
            row_of(i),
        )


def _int_column(path: Path, name: str, col: np.ndarray, row_of) -> np.ndarray:
    """An integer column (|v| <= 2**53) as int64 (error naming the row otherwise)."""
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(col) & (col == np.round(col)) & (np.abs(col) <= _MAX_EXACT_INT)
    if not ok.all():
        i = int(np.argmin(ok))
        raise LogFormatError(
            path, f"column '{name}': expected an integer, got {float(col[i])!r}", row_of(i)
        )
    return col.astype(np.int64)


# --------------------------------------------------------------------------------------------
# mission.json
# --------------------------------------------------------------------------------------------


def _number_list(
    path: Path,
    meta: Mapping,
    key: str,
    n: int,
    *,
    bounds: tuple[float, float] | None = None,
) -> np.ndarray:
    value = meta[key]
    what = f"{n} finite numbers"
    if bounds is not None:
        what = f"{n} positive numbers in [{bounds[0]:g}, {bounds[1]:g}]"
    ok = isinstance(value, list) and len(value) == n
    if ok:
        try:
            nums = [
                float(v) for v in value if isinstance(v, int | float) and not isinstance(v, bool)
            ]
        except OverflowError:
            nums = []
        ok = len(nums) == n and all(math.isfinite(v) for v in nums)
        if ok and bounds is not None:
            ok = all(bounds[0] <= v <= bounds[1] for v in nums)
    if not ok:
        raise LogFormatError(
            path, f"'{key}' must be a list of {what}, got {_short(repr(value), 60)}"
        )
    return np.array(nums, dtype=np.float64)


def _read_json_object(path: Path) -> Any:
    """The JSON content of ``path`` (UTF-8, optional BOM; size-limited), errors in one line."""
    size = os.stat(path).st_size
    if size > _MAX_MISSION_BYTES:
        raise LogFormatError(
            path, f"{size} bytes, more than {_MAX_MISSION_BYTES}: not a mission description"
        )
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as exc:
        row = raw[: exc.start].count(b"\n") + 1
        raise LogFormatError(
            path, f"invalid UTF-8 byte 0x{raw[exc.start]:02x} (the file must be UTF-8 text)", row
        ) from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LogFormatError(
            path, f"invalid JSON: {exc.msg} (column {exc.colno})", exc.lineno
        ) from None
    except RecursionError:
        raise LogFormatError(path, "invalid JSON: nested too deeply") from None
    except ValueError as exc:  # e.g. integer literal with too many digits
        raise LogFormatError(path, f"invalid JSON: {exc}") from None
    return meta


def _read_mission(path: Path) -> dict:
    """``mission.json``: a JSON object with a name and an initial pose (checked)."""
    meta = _read_json_object(path)
    if not isinstance(meta, dict):
        raise LogFormatError(path, f"must contain a JSON object, got {type(meta).__name__}")
    if "name" not in meta:
        raise LogFormatError(path, "missing required key 'name'")
    if not isinstance(meta["name"], str) or not meta["name"].strip():
        raise LogFormatError(
            path, f"'name' must be a non-empty string, got {_short(repr(meta['name']))}"
        )
    if "initial_pose" not in meta:
        raise LogFormatError(path, "missing required key 'initial_pose'")
    _number_list(path, meta, "initial_pose", 3)
    if "initial_velocity" in meta:
        _number_list(path, meta, "initial_velocity", 2)
    if "initial_pose_std" in meta:
        _number_list(path, meta, "initial_pose_std", 3, bounds=(_MIN_STD, _MAX_STD))
    if "sensors" in meta and not isinstance(meta["sensors"], dict):
        raise LogFormatError(
            path, f"'sensors' must be an object, got {type(meta['sensors']).__name__}"
        )
    return meta


# --------------------------------------------------------------------------------------------
# read_log
# --------------------------------------------------------------------------------------------


def read_log(path: str | os.PathLike) -> MissionLog:
    """Read and validate a mission directory.

    Raises:
      LogFormatError: one-line message naming the file, the row (if any) and the problem.
    """
    root = Path(path)
    if not root.exists():
        raise LogFormatError(root, "mission directory does not exist")
    if not root.is_dir():
        raise LogFormatError(root, "not a directory (expected a mission directory)")

    mission_path = root / _MISSION_FILE
    why = _not_regular(mission_path)
    if why is not None:
        raise LogFormatError(mission_path, "required file is missing" if why == "missing" else why)
    meta = _read_mission(mission_path)

    tables = _read_tables(root)
    _check_truth_tables(root, tables)
    return MissionLog(
        name=meta["name"],
        meta=meta,
        initial_pose=np.array(meta["initial_pose"], dtype=np.float64),
        imu=tables["imu"],  # type: ignore[arg-type]
        compass=tables["compass"],
        dvl=tables["dvl"],
        sonar=tables["sonar"],
        groundtruth=tables["groundtruth"],
        landmarks=tables["landmarks"],
        loops_gt=tables["loops_gt"],
        path=root,
        fixes=tables["fixes"],
    )


def _read_tables(root: Path) -> dict[str, dict[str, np.ndarray] | None]:
    """Every CSV table of the mission directory (None for an absent optional file)."""
    tables: dict[str, dict[str, np.ndarray] | None] = {}
    for field, (fname, required, optional) in FILES.items():
        fpath = root / fname
        # An optional file is absent only when nothing is there: a directory, a FIFO, a
        # dangling link or a link loop in its place is an error, never silently skipped.
        why = _not_regular(fpath)
        if why == "missing":
            if field == "imu":
                raise LogFormatError(fpath, "required file is missing")
            tables[field] = None
        elif why is not None:
            raise LogFormatError(fpath, why)
        else:
            tables[field] = read_csv_table(
                fpath, required, optional, min_rows=1 if field == "imu" else 0
            )
    return tables


def _check_truth_tables(root: Path, tables: dict) -> None:
    """Checks across rows of the truth files: paired velocities, loop intervals, unique ids;
    and the fixes' standard deviations (positive and finite)."""
    fixes = tables["fixes"]
    if fixes is not None:
        bad = ~((fixes["std"] >= _MIN_STD) & (fixes["std"] <= _MAX_STD))  # NaN fails too
        if bad.any():
            i = int(np.argmax(bad))
            fpath = root / FILES["fixes"][0]
            raise LogFormatError(
                fpath,
                f"column 'std': a fix's standard deviation [m] must lie in "
                f"[{_MIN_STD:g}, {_MAX_STD:g}], got {float(fixes['std'][i])!r}",
                int(_data_rows(fpath, i + 1)[i]),
            )
    gt = tables["groundtruth"]
    if gt is not None and ("vx" in gt) != ("vy" in gt):
        have, lack = ("vx", "vy") if "vx" in gt else ("vy", "vx")
        raise LogFormatError(
            root / FILES["groundtruth"][0], f"header: column '{have}' without '{lack}'", 1
        )
    loops = tables["loops_gt"]
    if loops is not None:
        bad = ~(loops["start"] <= loops["end"])
        if bad.any():
            i = int(np.argmax(bad))
            lpath = root / FILES["loops_gt"][0]
            rows = _data_rows(lpath, i + 1)
            start, end = float(loops["start"][i]), float(loops["end"][i])
            raise LogFormatError(
                lpath, f"start must be <= end, got start={start!r} end={end!r}", int(rows[i])
            )
    lm = tables["landmarks"]
    if lm is not None and len(lm["id"]) > 1:
        order = np.argsort(lm["id"], kind="stable")
        repeated = order[1:][lm["id"][order[1:]] == lm["id"][order[:-1]]]
        if repeated.size:
            i = int(repeated.min())  # the first row (in file order) that repeats an earlier id
            lpath = root / FILES["landmarks"][0]
            rows = _data_rows(lpath, i + 1)
            raise LogFormatError(lpath, f"duplicate landmark id {int(lm['id'][i])}", int(rows[i]))


def _data_rows(path: str | os.PathLike, n: int) -> np.ndarray:
    """Row numbers of the first ``n`` data rows of an already validated CSV file."""
    path = Path(path)
    with open(path, encoding="utf-8", newline=None) as f:
        header_row = 0
        for row, line in enumerate(f, start=1):
            if line.removeprefix("\ufeff").strip():
                header_row = row
                break
    return _fast_rows(path, header_row, n)


# --------------------------------------------------------------------------------------------
# write_log
# --------------------------------------------------------------------------------------------

_CHUNK_ROWS = 200_000


def _prepare_table(field: str, table: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Validate one table for writing; return columns in canonical order with canonical dtypes."""
    fname, required, optional = FILES[field]
    if not isinstance(table, Mapping):
        raise ValueError(f"{field}: expected a dict of arrays, got {type(table).__name__}")
    unknown = [k for k in table if k not in required and k not in optional]
    if unknown:
        raise ValueError(f"{field}: unknown column(s) {unknown} for {fname}")
    missing = [k for k in required if k not in table]
    if missing:
        raise ValueError(f"{field}: missing required column(s) {missing} for {fname}")
    out: dict[str, np.ndarray] = {}
    length = None
    for name in (*required, *optional):
        if name not in table:
            continue
        arr = np.asarray(table[name])
        if arr.ndim != 1:
            raise ValueError(f"{field}['{name}']: expected a 1-D array, got shape {arr.shape}")
        arr = _int_for_writing(field, name, arr) if name in _INT_COLUMNS else arr.astype(float)
        if length is not None and len(arr) != length:
            raise ValueError(f"{field}: columns have different lengths")
        length = len(arr)
        out[name] = arr
    return out


def _int_for_writing(field: str, name: str, arr: np.ndarray) -> np.ndarray:
    """An id column for writing: integral values as int64, |v| <= 2**53 (ValueError)."""
    if arr.dtype.kind in "iub":
        arr = arr.astype(np.int64)
    else:
        f = arr.astype(np.float64)
        if not (np.isfinite(f) & (f == np.round(f))).all():
            raise ValueError(f"{field}['{name}']: values must be integers")
        arr = f.astype(np.int64)
    if (np.abs(arr) > _MAX_EXACT_INT).any():
        raise ValueError(f"{field}['{name}']: |value| must be <= 2**53")
    return arr


def _write_csv(path: Path, columns: Mapping[str, np.ndarray]) -> None:
    """Write one CSV: header, then rows; floats via repr() (shortest exact round trip)."""
    names = list(columns)
    n = len(next(iter(columns.values())))
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(",".join(names) + "\n")
        for start in range(0, n, _CHUNK_ROWS):
            stop = min(n, start + _CHUNK_ROWS)
            cells = []
            for name in names:
                col = columns[name][start:stop].tolist()
                cells.append(list(map(str, col)) if name in _INT_COLUMNS else list(map(repr, col)))
            f.write("\n".join(map(",".join, zip(*cells, strict=True))))
            f.write("\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"mission.json: value of type {type(obj).__name__} is not JSON serialisable")


def _write_mission(path: Path, content: dict) -> None:
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        json.dump(content, f, indent=2, default=_json_default)
        f.write("\n")


def write_log(
    path: str | os.PathLike, log: MissionLog, overwrite: bool = False, *, marker: str | None = None
) -> Path:
    """Write ``log`` as a mission directory at ``path``, atomically.

    Everything is written into a temporary sibling directory which is then renamed into place.
    With ``overwrite=True`` an existing directory is replaced; if anything fails before the final
    swap it is left intact. Floats are written with ``repr`` (exact round trip), ids as integers.
    Only fields that are not ``None`` get a file. ``marker``: the name of the command writing
    it, recorded in the folder (see :mod:`jaxslam.outputs`).

    Raises:
      FileExistsError: ``path`` exists and ``overwrite`` is False (or it is not a directory).
      ValueError: the log's tables are malformed (unknown/missing columns, unequal lengths).
    """
    target = Path(path)
    if target.exists() or target.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{target}: already exists (pass overwrite=True to replace it)")
        if not target.is_dir() or target.is_symlink():
            raise FileExistsError(f"{target}: exists and is not a directory; not replacing it")

    # Validate everything before touching the file system.
    pose = np.asarray(log.initial_pose, dtype=np.float64)
    if pose.shape != (3,):
        raise ValueError(f"initial_pose: expected shape (3,), got {pose.shape}")
    if not isinstance(log.name, str) or not log.name.strip():
        raise ValueError(f"name: expected a non-empty string, got {log.name!r}")
    if log.imu is None:
        raise ValueError("imu: required")
    tables = {
        field: _prepare_table(field, getattr(log, field))
        for field in FILES
        if getattr(log, field) is not None
    }
    content: dict[str, Any] = {"name": log.name, "initial_pose": pose.tolist()}
    content.update((k, v) for k, v in dict(log.meta or {}).items() if k not in content)

    with atomic_directory(target, marker=marker) as tmp:
        _write_mission(tmp / _MISSION_FILE, content)
        for field, columns in tables.items():
            _write_csv(tmp / FILES[field][0], columns)
    return target


def read_npz_arrays(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` archive ``path``, loaded without unpickling anything.

    Raises:
      ValueError: a one-line problem (without the path) for anything but such an archive: a
        text file, a single ``.npy`` array, a truncated archive, an array of Python objects.
    """
    with open(path, "rb") as fh:
        head = fh.read(6)
    if not zipfile.is_zipfile(path):
        if head == b"\x93NUMPY":
            raise ValueError("a single .npy array, not an .npz archive")
        raise ValueError("not an .npz archive")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as exc:
        if "pickle" in str(exc) or "Object arrays" in str(exc):
            raise ValueError("holds Python objects (never unpickled)") from None
        raise ValueError(" ".join(str(exc).split())) from None
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        raise ValueError(f"unreadable archive ({' '.join(str(exc).split())})") from None


def replace_marked_block(path: str | os.PathLike, marker: str, text: str) -> bool:
    """Replace what lies between the lines ``<!-- marker -->`` and ``<!-- /marker -->`` of the
    text file ``path`` with ``text`` (atomically; used to keep generated tables in documents).
    Returns False, the file untouched, where either marker is missing."""
    start, end = f"<!-- {marker} -->", f"<!-- /{marker} -->"
    s = Path(path).read_text()
    if start not in s or end not in s.split(start, 1)[1]:
        return False
    head, rest = s.split(start, 1)
    write_text_atomic(path, head + start + "\n" + text + "\n" + end + rest.split(end, 1)[1])
    return True
