"""Readers: every supported on-disk format becomes a canonical :class:`~hstorch.data.schema.Recording`.

Formats
-------
``eth_ucy``
    Whitespace-separated ``frame agent_id x y`` rows without a header (the standard ETH/UCY release).
    Frames step by 10 per 0.4 s sample, so one frame number is 0.04 s; ``dt`` is inferred from the most
    common frame step unless given.
``table`` (generic CSV or Parquet)
    Columns named as in the canonical schema: ``agent_id``, ``x``, ``y`` and ``timestamp`` (seconds),
    optional ``frame``, ``z``, ``head_yaw`` and ``kp00_x`` .. ``kp32_z``. Aliases accepted:
    ``id``/``track_id``/``ped_id`` for ``agent_id``, ``t``/``time`` for ``timestamp``, ``yaw`` for
    ``head_yaw``; names are matched regardless of case. Fields may be separated by ``,``, ``;`` (then
    decimals may be written with ``,``) or tabs. Timestamps are seconds (``time_unit`` converts ms, us or
    ns; an inferred step over 10 s is refused as another unit), or date-times (ISO 8601 text or a datetime
    column: seconds since the Unix epoch). A median speed over 15 m/s between a
    track's observations is warned about (positions must be metres). Without ``timestamp`` the table
    needs ``frame`` and an explicit ``dt`` (``timestamp = frame * dt``). Without ``frame``, the frame is
    the step index on the ``dt`` grid.
    Timestamps on no common grid (a log stamped detection by detection): ``dt`` is the log's step
    (:func:`~hstorch.data.schema.infer_step`) and the frame the index of the distinct timestamp;
    :func:`read_on_grid` resamples such files.

Validation (all formats): a clear :class:`DataFormatError` naming the file, line (CSV/txt: the 1-based
line in the file; Parquet: the 0-based row) and column for missing columns, non-numeric values,
infinities, missing ids or times, duplicate (frame, agent) rows and time going backwards (within a track,
for tables: a table written track by track is sorted by time).

Empty files: a file with no data rows (an empty ``eth_ucy`` file, or a table with only a header) reads as
an empty recording, with a warning. ``dt`` is then the explicit one, or 0.4 s for ``eth_ucy`` and
unknown (None) for tables; an empty recording yields no windows.
"""

from __future__ import annotations

import contextlib
import difflib
import logging
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from .schema import (
    ALL_COLUMNS,
    FAR_APART,
    KEYPOINT_COLUMNS,
    DataFormatError,
    Recording,
    infer_step,
    keypoint_reach_message,
    keypoints_out_of_reach,
    median_speed,
    on_grid,
    split_at_jumps,
    track_jumps,
)

log = logging.getLogger(__name__)

ETH_UCY_SECONDS_PER_FRAME = 0.04  # frame step 10 = 0.4 s
ETH_UCY_DEFAULT_DT = 0.4
_ALIASES = {"id": "agent_id", "track_id": "agent_id", "ped_id": "agent_id", "t": "timestamp",
            "time": "timestamp", "yaw": "head_yaw"}
_FLOAT32 = set(KEYPOINT_COLUMNS)
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}  # seconds per unit of a table's timestamps
MAX_INFERRED_STEP = 10.0  # s: an inferred step longer than this means timestamps in another unit
MAX_MEDIAN_SPEED = 15.0  # m/s: people walk at 1-2 m/s; faster than this means positions in another unit

READERS: dict[str, Callable[..., Recording]] = {}


def register_reader(name: str) -> Callable[[Callable[..., Recording]], Callable[..., Recording]]:
    def deco(fn: Callable[..., Recording]) -> Callable[..., Recording]:
        READERS[name] = fn
        return fn
    return deco


def read_recording(path: str | Path, format: str = "auto", dt: float | None = None, time_unit: str = "s"
                   ) -> Recording:
    """Read one file of ``format`` (``auto``: ``.parquet``/``.csv`` -> table, ``.txt`` -> eth_ucy, ``.bag`` or a
    ROS 2 bag folder -> rosbag).
    ``time_unit``: of a table's timestamps (``s``, ``ms``, ``us``, ``ns``; the recording is in seconds)."""
    from .rosbag import is_rosbag

    path = Path(path)
    if format == "auto" and is_rosbag(path):
        format = "rosbag"
    if path.is_dir() and format != "rosbag":
        raise DataFormatError("a folder, not a recording: name one of its files", path=path)
    if format == "auto":
        format = {x: fmt for fmt, xs in RECORDING_SUFFIXES.items() for x in xs}.get(path.suffix.lower(), "")
        if not format:
            raise DataFormatError(f"cannot tell the format from the suffix '{path.suffix}'; "
                                  f"choose one of {sorted(READERS)}", path=path)
    if format not in READERS:
        raise ValueError(f"unknown format '{format}'; choose one of {sorted(READERS)}")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if time_unit != "s":
        if format != "table":
            raise ValueError(f"time_unit is for tables with a timestamp column, not the {format} format")
        return READERS[format](path, dt=dt, time_unit=time_unit)
    return READERS[format](path, dt=dt)


RECORDING_SUFFIXES = {"eth_ucy": (".txt",), "table": (".csv", ".parquet", ".pq"), "rosbag": (".bag",)}


def recording_files(paths: Iterable[str | Path], format: str = "auto") -> list[Path]:
    """``paths`` with every folder replaced by the recordings under it (recursively, sorted): the files of
    ``format``'s suffixes (``auto``: every format's)."""
    from .rosbag import is_rosbag

    suffixes = RECORDING_SUFFIXES.get(format) or tuple(x for v in RECORDING_SUFFIXES.values() for x in v)
    bags = format in ("auto", "rosbag")
    out: list[Path] = []
    for path in map(Path, paths):
        if not path.is_dir() or (bags and is_rosbag(path)):
            out.append(path)
            continue
        folders = sorted(m.parent for m in path.rglob("metadata.yaml") if is_rosbag(m.parent)) if bags else []
        found = sorted([*(f for f in path.rglob("*") if f.is_file() and f.suffix.lower() in suffixes
                          and not any(f.is_relative_to(b) for b in folders)), *folders])
        if not found:
            raise FileNotFoundError(f"{path}: a folder with no {'/'.join(suffixes)} recordings in it")
        out.extend(found)
    return out


def read_on_grid(paths: Iterable[str | Path], dt: float | None = None, resample: float | None = None,
                 split_jumps: bool = False) -> list[Recording]:
    """Read recordings (a folder: every recording under it) and put each on a time grid, ready to cut
    windows from: of ``resample`` seconds when
    given (a model's step, or one step for logs of several rates), else of the file's own ``dt``. A file
    already on that grid is kept as it is; any other (a log timestamped detection by detection, or another
    rate) is resampled (:func:`hstorch.data.resample.to_grid`), with a warning that says so. With
    ``split_jumps``, tracks are first cut where they jump (:func:`~hstorch.data.schema.split_at_jumps`; a
    tracker's id switch), with a warning that counts the cuts."""
    from .resample import to_grid

    out = []
    for path in recording_files(paths):
        with quiet_jump_warning(split_jumps):  # cut below and counted
            rec = read_recording(path, dt=dt)
        if split_jumps and (cut := split_at_jumps(rec.tracks))[1]:
            rec = replace(rec, tracks=cut[0])
            log.warning("%s: cut %d jump(s) (tracks faster than anyone moves): a track's rows from its k-th jump "
                        "on go on as the track <id>~k", path, cut[1])
        grid = to_grid(rec, resample) if rec.num_rows else rec
        if grid.tracks is not rec.tracks:  # resampled, not kept or relabelled
            log.warning("%s: resampled %s onto a %g s grid", path, f"from a {rec.dt:g} s grid" if rec.on_grid()
                        else f"from timestamps on no grid (a {rec.dt:g} s step, {1 / rec.dt:g} Hz)", grid.dt)
        out.append(grid)
    return out


# ------------------------------------------------------------------------------------------------------
# shared validation
# ------------------------------------------------------------------------------------------------------
class _Where:
    """Maps a 0-based data row to where a user finds it: a file line (text) or a row number (Parquet)."""

    def __init__(self, lines: np.ndarray | None, rows: np.ndarray | None = None) -> None:
        self.lines, self.rows = lines, rows  # rows: the file's row of each data row, once they are reordered

    def permuted(self, order: np.ndarray) -> _Where:
        """The same places for the data rows taken in ``order``."""
        if self.lines is not None:
            return _Where(self.lines[order])
        return _Where(None, order if self.rows is None else self.rows[order])

    def _row(self, i: int) -> int:
        return int(self.rows[i]) if self.rows is not None else i

    def kw(self, i: int) -> dict:
        return {"line": int(self.lines[i])} if self.lines is not None else {}

    def suffix(self, i: int) -> str:
        return "" if self.lines is not None else f" (row {self._row(i)})"

    def name(self, i: int) -> str:
        return f"line {int(self.lines[i])}" if self.lines is not None else f"row {self._row(i)}"


def _data_line_numbers(path: Path, sep: str | None = None, skip: int = 0) -> np.ndarray:
    """1-based file line number of each non-blank line after the first ``skip`` (pandas skips blank lines).
    With ``sep``, also refuse a data line with fewer fields than the header: pandas reads missing fields as
    empty, so a row cut short (a log written while the robot lost power) would pass as a missing position."""
    numbers, counts = [], []
    with open(path, encoding="utf-8", errors="replace") as f:
        for i, line in enumerate(f):
            if i >= skip and line.strip():
                numbers.append(i + 1)
                if sep is not None:
                    counts.append(line.count(sep))
    if sep is not None and counts and (short := [j for j, n in enumerate(counts) if n < counts[0]]):
        _refuse_short_line(path, sep, numbers[0], numbers[short[0]])
    return np.array(numbers, np.int64)


def _refuse_short_line(path: Path, sep: str, header_line: int, line: int) -> None:
    """Count the fields of the two lines again with ``csv`` (quoted separators) and refuse a short one."""
    import csv

    with open(path, encoding="utf-8", errors="replace") as f:
        text = {i + 1: t for i, t in enumerate(f) if i + 1 in (header_line, line)}
    header, row = (next(csv.reader([text[n]], delimiter=sep, skipinitialspace=True)) for n in (header_line, line))
    if len(row) < len(header):
        raise DataFormatError(f"{len(row)} fields where the header has {len(header)} ({', '.join(header)}): "
                              "a line cut short", path=path, line=line)


def _to_numeric(raw: pd.DataFrame, columns: list[str], path: Path, where: _Where) -> pd.DataFrame:
    """Coerce ``columns`` to float, failing on the first value that is not a number or is infinite."""
    out = {}
    for col in columns:
        s = raw[col]
        if pd.api.types.is_numeric_dtype(s):
            num = s.astype(np.float64)
        else:
            num = pd.to_numeric(s, errors="coerce")
            text = s.astype("string").str.strip().fillna("")
            bad = num.isna().to_numpy() & s.notna().to_numpy() & (text != "").to_numpy()
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise DataFormatError(f"non-numeric value {s.iloc[i]!r}{where.suffix(i)}",
                                      path=path, column=col, **where.kw(i))
            num = num.astype(np.float64)
        inf = np.isinf(num.to_numpy())
        if inf.any():
            i = int(np.flatnonzero(inf)[0])
            raise DataFormatError(f"infinite value {num.iloc[i]}{where.suffix(i)}",
                                  path=path, column=col, **where.kw(i))
        out[col] = num
    return pd.DataFrame(out, index=raw.index)


def _require(df: pd.DataFrame, col: str, path: Path, where: _Where, *, whole: bool = False) -> None:
    """Fail on the first row where ``col`` is missing (or, with ``whole``, not a whole number)."""
    v = df[col].to_numpy(np.float64)
    miss = np.isnan(v)
    if miss.any():
        i = int(np.flatnonzero(miss)[0])
        raise DataFormatError(f"missing value{where.suffix(i)}; '{col}' is required in every row",
                              path=path, column=col, **where.kw(i))
    if whole and (frac := np.mod(v, 1) != 0).any():
        i = int(np.flatnonzero(frac)[0])
        raise DataFormatError(f"{col} {v[i]} is not a whole number{where.suffix(i)}", path=path,
                              column=col, **where.kw(i))


def _check_order_and_duplicates(df: pd.DataFrame, path: Path, where: _Where) -> None:
    t = df["timestamp"].to_numpy()
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise DataFormatError(f"time goes backwards: {t[i]} after {t[i - 1]}{where.suffix(i)}; "
                              "rows must be in non-decreasing time order", path=path, column="timestamp",
                              **where.kw(i))
    dup = df.duplicated(subset=["frame", "agent_id"], keep=False).to_numpy()
    if dup.any():
        rows = np.flatnonzero(dup)
        i = int(rows[0])
        f, a = df["frame"].iloc[i], df["agent_id"].iloc[i]
        same = rows[(df["frame"].to_numpy()[rows] == f) & (df["agent_id"].to_numpy()[rows] == a)]
        j = int(same[1])
        at = f"timestamp {df['timestamp'].iloc[j]:.15g} (frame {f})"  # (a file of timestamps has no frames)
        raise DataFormatError(f"duplicate row for {at}, agent {a} (first at {where.name(i)})"
                              f"{where.suffix(j)}", path=path, column="agent_id", **where.kw(j))


def _refuse_far_apart(df: pd.DataFrame, path: Path, where: _Where) -> None:
    """Refuse a row more than ``FAR_APART`` metres from the median position of its frame's rows, or from the
    same track's observation before: a tracker's placeholder for a lost track (1e9) or another unit, which
    would take the float32 precision of everyone's prediction in every window it is in."""
    xy = df[["x", "y"]].to_numpy(np.float64)
    seen = np.isfinite(xy).all(1)
    if seen.sum() < 2:
        return
    rows = np.flatnonzero(seen)
    frame = pd.Series(df["frame"].to_numpy()[rows])
    med = pd.DataFrame(xy[rows], columns=["x", "y"]).groupby(frame.to_numpy()).transform("median").to_numpy()
    d = np.hypot(*(xy[rows] - med).T)
    far = np.flatnonzero(d > FAR_APART)
    ids, t = df["agent_id"].to_numpy()[rows], df["timestamp"].to_numpy(np.float64)[rows]
    order = np.lexsort((t, pd.factorize(ids)[0]))  # each track's observations in time order
    jump = np.hypot(*np.diff(xy[rows][order], axis=0).T)
    jumps = np.flatnonzero((jump > FAR_APART) & (ids[order][1:] == ids[order][:-1]))
    if not far.size and not jumps.size:
        return
    if jumps.size:  # first: it names the track's odd row where a frame of two rows could not tell which
        k = int(jumps[0])
        i, before = int(rows[order[k + 1]]), int(rows[order[k]])
        what = f"{jump[k]:.3g} m from the same track's observation before ({where.name(before)})"
    else:
        i = int(rows[far[0]])
        what = f"{d[far[0]]:.3g} m from the median of its frame's rows"
    raise DataFormatError(f"position ({xy[i, 0]:.6g}, {xy[i, 1]:.6g}) is {what}{where.suffix(i)}: a tracker's "
                          "placeholder for a lost track? x and y must be metres; leave both empty where the "
                          "person was not seen", path=path, column="x", **where.kw(i))


def _refuse_keypoints_out_of_reach(df: pd.DataFrame, path: Path, where: _Where) -> None:
    """Refuse a row with a keypoint more than ``KEYPOINT_REACH`` metres from the body centre: keypoints in
    another frame or unit, which the model would read as a posture (it takes them as they are)."""
    if KEYPOINT_COLUMNS[0] not in df.columns:
        return
    cols = [df.columns.get_loc(c) for c in KEYPOINT_COLUMNS]
    for start in range(0, len(df), 1 << 16):  # in blocks of rows: a whole table's keypoints may be gigabytes
        kp = df.iloc[start:start + (1 << 16), cols].to_numpy(np.float32).reshape(-1, 33, 3)
        if (bad := keypoints_out_of_reach(kp)) is not None:
            j, lm, dist = bad
            i = start + j
            raise DataFormatError(keypoint_reach_message(lm, kp[j, lm], dist, where.suffix(i)), path=path,
                                  column=KEYPOINT_COLUMNS[3 * lm + int(np.nanargmax(np.abs(kp[j, lm])))],
                                  **where.kw(i))


def _in_time_order(df: pd.DataFrame, path: Path, where: _Where) -> tuple[pd.DataFrame, _Where, np.ndarray | None]:
    """The rows in time order: a table written track by track (each track's rows in time order, one
    block after another) is sorted by time, stably (None: already in order); a track whose own time goes
    backwards is an error."""
    t = df["timestamp"].to_numpy()
    if not (np.diff(t) < 0).any():
        return df, where, None
    codes = pd.factorize(df["agent_id"])[0]
    by_track = np.lexsort((np.arange(len(t)), codes))  # each track's rows, in file order
    back = (np.diff(t[by_track]) < 0) & (np.diff(codes[by_track]) == 0)
    if back.any():
        k = int(np.flatnonzero(back)[0])
        i, j = int(by_track[k]), int(by_track[k + 1])
        raise DataFormatError(f"time goes backwards for agent {df['agent_id'].iloc[j]}: {t[j]} after {t[i]} "
                              f"({where.name(i)}){where.suffix(j)}; each track's rows must be in time order",
                              path=path, column="timestamp", **where.kw(j))
    order = np.argsort(t, kind="stable")
    log.info("%s: rows sorted by time (the table lists its tracks one after another)", path)
    return df.iloc[order].reset_index(drop=True), where.permuted(order), order


def _integral_ids(ids: pd.Series) -> pd.Series:
    """Agent ids as int64 when every id is a whole number, else as strings."""
    num = pd.to_numeric(ids, errors="coerce")
    if num.notna().all() and np.all(np.mod(num.to_numpy(np.float64), 1) == 0):
        return num.astype(np.int64)
    return ids.astype(str)


def _warn_empty(path: Path) -> None:
    warnings.warn(f"{path}: no data rows; read as an empty recording", stacklevel=3)


# ------------------------------------------------------------------------------------------------------
# ETH/UCY
# ------------------------------------------------------------------------------------------------------
@register_reader("eth_ucy")
def read_eth_ucy_file(path: str | Path, dt: float | None = None) -> Recording:
    """Read one ETH/UCY ``frame id x y`` file. ``dt`` (s per sample) is inferred from the frame step."""
    path = Path(path)
    names = ["frame", "agent_id", "x", "y"]
    try:  # no names: with fewer names than fields pandas would take the first fields for an index
        raw = pd.read_csv(path, sep=r"\s+", header=None, dtype=str, engine="python")
    except pd.errors.EmptyDataError:
        raw = pd.DataFrame(columns=names, dtype=str)
    except pd.errors.ParserError:  # more fields on some line than on the first
        raw = None
    if raw is None or raw.shape[1] != len(names) or raw.isna().any().any():  # NaN: maybe a line cut short
        _refuse_eth_ucy_field_counts(path)
    raw.columns = names
    if len(raw) == 0:
        _warn_empty(path)
        dt = dt or ETH_UCY_DEFAULT_DT
        return Recording(_empty_tracks(), dt=dt, name=path.stem, source=str(path),
                         meta={"dt_source": "explicit" if dt else "ETH/UCY default (empty file)"})
    where = _Where(_data_line_numbers(path))
    raw.index = pd.RangeIndex(len(raw))
    num = _to_numeric(raw, names, path, where)
    for col in names:
        _require(num, col, path, where, whole=col == "frame")
    frame = num["frame"].to_numpy().astype(np.int64)
    steps = np.diff(np.unique(frame))
    frame_step = int(np.bincount(steps).argmax()) if steps.size else 10
    if dt is None:
        dt = frame_step * ETH_UCY_SECONDS_PER_FRAME
        dt_source = f"inferred: frame step {frame_step} x {ETH_UCY_SECONDS_PER_FRAME} s per frame"
    else:
        dt_source = "explicit"
    log.info("%s: dt = %.4g s (%s)", path, dt, dt_source)
    df = pd.DataFrame({
        "timestamp": frame * (dt / frame_step),
        "frame": frame,
        "agent_id": _integral_ids(num["agent_id"]),
        "x": num["x"].to_numpy(),
        "y": num["y"].to_numpy(),
    })
    _check_order_and_duplicates(df, path, where)
    _refuse_far_apart(df, path, where)
    _warn_jumps(df, path, where)
    return Recording(df, dt=float(dt), name=path.stem, source=str(path),
                     meta={"dt_source": dt_source, "frame_step": frame_step})


def _refuse_eth_ucy_field_counts(path: Path) -> None:
    """Raise for the first line of ``path`` that has other than the 4 fields of the eth_ucy format."""
    with open(path, encoding="utf-8", errors="replace") as f:
        for i, text in enumerate(f):
            if (n := len(text.split())) and n != 4:
                hint = (" (a BIWI obsmat.txt, whose columns are frame, id, x, z, y, vx, vz, vy? keep the 1st, "
                        "2nd, 3rd and 5th)" if n == 8 else "")
                raise DataFormatError(f"{n} fields; the eth_ucy format has 4, 'frame id x y', separated by "
                                      f"spaces or tabs{hint}", path=path, line=i + 1)


def _empty_tracks() -> pd.DataFrame:
    return pd.DataFrame({"timestamp": pd.Series(dtype=np.float64), "frame": pd.Series(dtype=np.int64),
                         "agent_id": pd.Series(dtype=np.int64), "x": pd.Series(dtype=np.float64),
                         "y": pd.Series(dtype=np.float64)})


# ------------------------------------------------------------------------------------------------------
# generic table (CSV / Parquet)
# ------------------------------------------------------------------------------------------------------
def canonical_column(column: object) -> str:
    """A header's canonical name: aliases resolved, case and surrounding spaces ignored (``X`` is ``x``)."""
    name = str(column).strip()
    low = name.lower()
    low = _ALIASES.get(low, low)
    return low if low in ALL_COLUMNS else name


def _preamble(path: Path) -> tuple[int, str, str | None]:
    """The lines before a CSV's header that are blank or comments (``# exported by ...``, as loggers write
    them) or a spreadsheet's ``sep=;`` line, the header line, and the separator that line names."""
    n, named = 0, None
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for n, line in enumerate(f):
            text, bare = line.strip(), line.rstrip("\r\n")
            if named is None and len(bare) == 5 and bare.lower().startswith("sep="):  # Excel's hint (sep=\t too)
                named = bare[4]
            elif text and not text.startswith("#"):
                return n, line, named
    return n + 1 if n else 0, "", named  # comments only: no header either


def _separator(head: str, named: str | None = None) -> str:
    """The CSV's field separator: the one a ``sep=`` line names; else ',' unless the header line has none
    and has ';' or tabs."""
    if named:
        return named
    if "," in head or not any(c in head for c in ";\t"):
        return ","
    return max(";\t", key=head.count)


@register_reader("rosbag")
def read_rosbag_file(path: str | Path, dt: float | None = None) -> Recording:
    """A ROS 1 bag or ROS 2 bag folder of tracked people, with the defaults of
    :func:`hstorch.data.rosbag.read_rosbag` (its one topic of people, in the tf tree's fixed frame)."""
    from .rosbag import read_rosbag

    return read_rosbag(path, dt=dt)


@register_reader("table")
def read_table_file(path: str | Path, dt: float | None = None, time_unit: str = "s") -> Recording:
    """Read a generic CSV or Parquet track table (see the module docstring for its columns); ``time_unit``:
    of its timestamps (``s``, ``ms``, ``us``, ``ns``), converted to seconds."""
    return read_table_with(path, (), dt, time_unit)[0]


def read_table_with(path: str | Path, extra: Sequence[str], dt: float | None = None, time_unit: str = "s"
                    ) -> tuple[Recording, pd.DataFrame]:
    """:func:`read_table_file` of a table that also holds the columns ``extra`` (e.g. ``hst pose``'s image
    names), which may be absent: the recording, and those columns as read (CSV: strings; NaN where
    empty), row for row with ``recording.tracks``."""
    path = Path(path)
    sep, recorded, kept = ",", None, {}  # the dt and meta a canonical Parquet file (Recording.to_parquet) carries
    if path.suffix.lower() in (".parquet", ".pq"):
        raw = pd.read_parquet(path)
        where, header = _Where(None), {}
        recorded, kept = Recording.recorded_dt(path), Recording.recorded_meta(path)
    else:
        skip, head, named = _preamble(path)
        sep = _separator(head, named)
        try:
            raw = pd.read_csv(path, dtype=str, skipinitialspace=True, sep=sep, skiprows=skip)
        except pd.errors.EmptyDataError as e:
            raise DataFormatError("empty file: a table needs at least a header line", path=path) from e
        except pd.errors.ParserError as e:
            raise DataFormatError(f"malformed CSV: {e}", path=path) from e
        lines = _data_line_numbers(path, sep, skip)
        where, header = _Where(lines[1:]), {"line": int(lines[0])}
    rec, extras = _table(raw, path, where, header, sep, recorded, extra, dt, time_unit, path.stem, str(path))
    # the robot's path, scene points, ... of a converted or synthetic recording (hst replay, the 7 m rule)
    rec.meta = {**{k: v for k, v in kept.items() if k != "dt_source"}, **rec.meta}
    return rec, extras


def recording_from_table(df: pd.DataFrame, dt: float | None = None, time_unit: str = "s", name: str = "table"
                         ) -> Recording:
    """A recording from a track table in memory (a DataFrame with the columns a table file has: aliases,
    any case, ``frame`` optional), read and checked as :func:`read_table_file` reads a file; errors name
    ``name`` and the 0-based row."""
    return _table(df.copy(), Path(name), _Where(None), {}, ",", None, (), dt, time_unit, name, name)[0]


def _table(raw: pd.DataFrame, path: Path, where: _Where, header: dict, sep: str, recorded: float | None,
           extra: Sequence[str], dt: float | None, time_unit: str, name: str, source: str
           ) -> tuple[Recording, pd.DataFrame]:
    """The canonical recording of a raw table (and its ``extra`` columns), checked."""
    if time_unit not in TIME_UNITS:
        raise ValueError(f"time_unit must be one of {list(TIME_UNITS)}, got {time_unit!r}")
    trailing = [c for c in raw.columns if str(c).startswith("Unnamed: ") and raw[c].isna().all()]
    raw = raw.drop(columns=trailing)  # a header without a name over nothing: a separator at the lines' ends
    raw = raw.rename(columns={c: str(c).strip() if str(c).strip() in extra else canonical_column(c)
                              for c in raw.columns})
    extras = raw[[c for c in raw.columns if c in extra]].reset_index(drop=True)
    raw = raw.drop(columns=list(extras.columns))
    unknown = [c for c in raw.columns if c not in ALL_COLUMNS]
    known = ("the track columns: agent_id, x, y, timestamp and optionally frame, z, head_yaw, kp00_x..kp32_z"
             + (f"; and here also {', '.join(extra)}" if extra else ""))
    for c in unknown:  # a typo of a track column is an error; any other column (a tracker's own) is dropped
        if near := difflib.get_close_matches(str(c).lower(), [*ALL_COLUMNS, *_ALIASES, *extra], n=1, cutoff=0.8):
            raise DataFormatError(f"unknown column {c!r}: did you mean {near[0]!r}? ({known})", path=path,
                                  column=str(c), **header)
    if unknown:
        log.warning("%s: ignoring column(s) %s (not %s)", path, ", ".join(map(repr, unknown)), known)
        raw = raw.drop(columns=unknown)
    missing = [c for c in ("agent_id", "x", "y") if c not in raw.columns]
    if "timestamp" not in raw.columns and "frame" not in raw.columns:
        missing.append("timestamp")
    if missing:
        raise DataFormatError(f"missing required columns {missing}", path=path, column=missing[0], **header)
    absent = [c for c in KEYPOINT_COLUMNS if c not in raw.columns]
    if 0 < len(absent) < len(KEYPOINT_COLUMNS):
        raise DataFormatError(f"keypoints need all 99 columns kp00_x..kp32_z; {len(absent)} are missing",
                              path=path, column=absent[0], **header)
    if len(raw) == 0:
        _warn_empty(path)
    raw.index = pd.RangeIndex(len(raw))
    for c in ("x", "y"):  # map or UTM coordinates stored as float32 have lost their centimetres already
        if c in raw.columns and raw[c].dtype == np.float32 and raw[c].notna().any():
            big = np.float32(np.nanmax(np.abs(raw[c].to_numpy())))
            if (step := float(np.spacing(big))) > 0.01:
                log.warning("%s: column %r is float32, which near %.6g m resolves only %g m: positions are that "
                            "coarse; write them as float64", path, c, float(big), step)
    if "timestamp" in raw.columns and raw["timestamp"].dtype == np.float32 and raw["timestamp"].notna().any():
        big = np.float32(np.nanmax(np.abs(raw["timestamp"].to_numpy())))
        if (step := float(np.spacing(big))) > 1e-3:  # epoch seconds in float32 are 128 s apart
            raise DataFormatError(f"timestamps are float32, which near {float(big):.6g} s resolve only {step:g} s: "
                                  "write them as float64 (or as date-times)", path=path, column="timestamp")
    if "timestamp" in raw.columns:  # date-times (ISO 8601 text, or a datetime column) as seconds since the epoch
        raw["timestamp"] = _datetimes_as_seconds(raw["timestamp"], path, where)
    if sep == ";":  # a table written with ';' between fields may write its decimals with ',' (1,25)
        for c in raw.columns:
            if c != "agent_id" and not pd.api.types.is_numeric_dtype(raw[c]):
                raw[c] = raw[c].str.replace(",", ".", regex=False)
    num = _to_numeric(raw, [c for c in raw.columns if c != "agent_id"], path, where)
    half = num["x"].isna().to_numpy() != num["y"].isna().to_numpy()
    if half.any():  # NaN in both is a missing observation; in one of them, likely a defect of the log
        i = int(np.flatnonzero(half)[0])
        given, lost = ("x", "y") if np.isnan(num["y"].iloc[i]) else ("y", "x")
        log.warning("%s: %d row(s) with one coordinate and not the other, e.g. %s %g without %s (%s): they count "
                    "as missing observations", path, int(half.sum()), given, num[given].iloc[i], lost, where.name(i))
    if "timestamp" in num.columns and time_unit != "s":
        num["timestamp"] = num["timestamp"] * TIME_UNITS[time_unit]
    ids = raw["agent_id"]
    if not pd.api.types.is_numeric_dtype(ids):
        ids = ids.astype("string").str.strip().replace("", pd.NA)
    if (miss := ids.isna().to_numpy()).any():
        i = int(np.flatnonzero(miss)[0])
        raise DataFormatError(f"missing agent id{where.suffix(i)}", path=path, column="agent_id",
                              **where.kw(i))
    num["agent_id"] = _integral_ids(ids)
    irregular = False  # timestamps off the dt grid
    if "timestamp" not in num.columns:
        if dt is None:
            raise DataFormatError("no 'timestamp' column: pass dt explicitly to use timestamp = frame * dt",
                                  path=path, column="timestamp")
        _require(num, "frame", path, where, whole=True)
        num["timestamp"] = num["frame"] * dt
        dt_source = "explicit; timestamp = frame * dt"
    else:
        _require(num, "timestamp", path, where)
        dt_source = "explicit"
        if dt is None and recorded is not None and on_grid(num["timestamp"].to_numpy(), recorded):
            dt, dt_source = recorded, "recorded in the file"
        elif dt is None:
            dt, dt_source = infer_step(num)
            if dt is not None and dt > MAX_INFERRED_STEP:
                _refuse_long_step(dt, path, **header)
        irregular = dt is not None and not on_grid(num["timestamp"].to_numpy(), dt)
    if "frame" in num.columns:
        _require(num, "frame", path, where, whole=True)
        num["frame"] = num["frame"].astype(np.int64)
    else:
        t = num["timestamp"].to_numpy()
        if irregular:  # off any grid: the frame is the index of the row's distinct timestamp
            num["frame"] = np.unique(t, return_inverse=True)[1].astype(np.int64)
        else:
            num["frame"] = np.rint((t - t.min()) / dt).astype(np.int64) if dt and t.size else 0
    num, where, order = _in_time_order(num, path, where)
    if order is not None:
        extras = extras.iloc[order].reset_index(drop=True)
    _check_order_and_duplicates(num, path, where)
    _refuse_far_apart(num, path, where)
    _refuse_keypoints_out_of_reach(num, path, where)
    for c in _FLOAT32.intersection(num.columns):
        num[c] = num[c].astype(np.float32)
    log.info("%s: dt = %s s (%s)", path, dt, dt_source)
    tracks = num[[c for c in ALL_COLUMNS if c in num.columns]].reset_index(drop=True)
    if (speed := median_speed(tracks)) > MAX_MEDIAN_SPEED:
        log.warning("%s: the median speed between a track's observations is %.3g m/s (people walk at 1-2 m/s): "
                    "x and y must be metres; are they millimetres or centimetres?", path, speed)
    _warn_jumps(tracks, path, where)
    if "head_yaw" in tracks.columns:
        _warn_yaw_in_degrees(tracks["head_yaw"].to_numpy(np.float64), path)
    rec = Recording(tracks, dt=dt, name=name, source=source, meta={"dt_source": dt_source})
    return rec, extras


JUMP_WARNING = "faster than anyone walks or runs"
"""Words of the readers' warning about tracks that jump (:func:`quiet_jump_warning` drops it)."""


@contextlib.contextmanager
def quiet_jump_warning(quiet: bool = True) -> Iterator[None]:
    """Drop the readers' warning about tracks that jump while ``quiet`` (for a caller that cuts them)."""
    def keep(record: logging.LogRecord) -> bool:
        return JUMP_WARNING not in str(record.msg)

    if quiet:
        log.addFilter(keep)
    try:
        yield
    finally:
        log.removeFilter(keep)


def _warn_jumps(tracks: pd.DataFrame, path: Path, where: _Where) -> None:
    """Warn when a track jumps (``track_jumps``: further than anyone walks or runs between two of its
    observations), naming the first jump's lines: the model would read it as a walk at that speed."""
    before, after = track_jumps(tracks)
    if not after.size:
        return
    i, j = int(before[0]), int(after[0])
    xy = tracks[["x", "y"]].to_numpy(np.float64)
    t = tracks["timestamp"].to_numpy(np.float64)
    dist, gap = float(np.hypot(*(xy[j] - xy[i]))), float(t[j] - t[i])
    log.warning("%s: %d jump(s) " + JUMP_WARNING + ", the first by agent %s: %.3g m in %.3g s (%.3g m/s) "
                "from %s to %s. A tracker's id switch? Training and evaluation windows read it as a walk at that "
                "speed (the online Predictor starts a new history there): give the track a new id from there, "
                "or pass --split-jumps (hst train, eval, calibrate, study, data convert), which cuts it there",
                path, after.size, tracks["agent_id"].iloc[j], dist, gap, dist / gap, where.name(i), where.name(j))


def _warn_yaw_in_degrees(yaw: np.ndarray, path: Path) -> None:
    """Warn when head yaw looks like degrees: most values beyond one turn (2 pi) and some beyond four. The
    model reads radians through their sine and cosine, so 90 degrees passed as 90 rad points another way; a
    yaw unwrapped over a turn or two (a person turning round) is fine."""
    yaw = np.abs(yaw[np.isfinite(yaw)])
    if yaw.size >= 5 and yaw.max() > 8 * np.pi and (beyond := float(np.mean(yaw > 2 * np.pi))) >= 0.5:
        log.warning("%s: head_yaw looks like degrees (%.0f%% of its values beyond one turn, 2 pi, up to %.4g): it "
                    "must be radians; convert with numpy.deg2rad", path, 100 * beyond, float(yaw.max()))


def _datetimes_as_seconds(ts: pd.Series, path: Path, where: _Where) -> pd.Series:
    """A timestamp column of date-times (a datetime dtype, or ISO 8601 text such as
    ``2026-12-21T10:00:00.400``; without a zone, UTC) as float seconds since the Unix epoch; any other
    column as it is."""
    if not pd.api.types.is_datetime64_any_dtype(ts):
        if pd.api.types.is_numeric_dtype(ts):
            return ts
        text = ts.astype("string").str.strip()
        given = text.notna() & (text != "")
        if not given.any() or not text[given].iloc[0][:10].count("-") == 2:  # numbers (or a typo: _to_numeric)
            return ts
        parsed = pd.to_datetime(text.where(given), format="ISO8601", utc=True, errors="coerce")
        if (bad := (parsed.isna() & given).to_numpy()).any():
            i = int(np.flatnonzero(bad)[0])
            raise DataFormatError(f"timestamp {ts.iloc[i]!r} is not an ISO 8601 date-time like the column's first "
                                  f"value {text[given].iloc[0]!r}{where.suffix(i)}", path=path, column="timestamp",
                                  **where.kw(i))
        ts = parsed
    elif ts.dt.tz is None:
        ts = ts.dt.tz_localize("UTC")
    return (ts - pd.Timestamp(0, tz="UTC")) / pd.Timedelta(seconds=1)


def _refuse_long_step(dt: float, path: Path, **where: int) -> None:
    """An inferred step of minutes or more: the timestamps are in another unit than seconds."""
    unit = next((u for u, f in list(TIME_UNITS.items())[1:] if dt * f <= MAX_INFERRED_STEP), "ns")
    raise DataFormatError(f"the step between timestamps is {dt:g} s, longer than any people tracker's: timestamps "
                          f"must be seconds. If they are {unit} ({dt * TIME_UNITS[unit]:g} s steps), convert the "
                          f"file once with `hst data convert {path} --out DIR --time-unit {unit}`; if the step "
                          "really is that long, pass dt explicitly (--dt)", path=path, column="timestamp", **where)


def write_table_csv(rec: Recording, path: str | Path) -> Path:
    """Write a recording as a generic CSV table (the inverse of :func:`read_table_file`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec.tracks.to_csv(path, index=False, float_format="%.17g")
    return path
