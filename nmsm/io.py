"""Read and write the motion files of a gait lab: ``.trc``, ``.mot``/``.sto`` and ``.c3d``.

Every reader returns pandas DataFrames indexed by time in seconds (index name ``time``)
with the sampling rate and units in ``DataFrame.attrs``; every writer produces a file that
OpenSim's own readers accept and writes it atomically (:func:`nmsm.runtime.atomic_write`),
so a failed write never leaves a partial file.

- :func:`read_trc` / :func:`write_trc`: marker trajectories. Columns are a MultiIndex
  ``(marker, 'x'|'y'|'z')`` in metres whatever the file's units (mm, cm, m).
- :func:`read_storage` / :func:`write_storage`: OpenSim storage files (``.mot``, ``.sto``)
  with version-1 headers (name line, ``version=1``, ``nRows``, ``nColumns``,
  ``inDegrees``), version-3 headers (``key=value`` lines written by TimeSeriesTable) and old
  headers without a version. ``inDegrees`` is reported, and rotational coordinates can be
  converted to radians with a model.
- :func:`read_c3d`: markers, analog channels (EMG ...) and force platforms of a C3D file
  (through ezc3d), platforms reduced to the ground reaction on the subject, its point of
  application (centre of pressure) and the free moment, in the lab frame.

A malformed or inconsistent file raises :class:`nmsm.errors.DataError` naming the file and,
where it applies, the line and the column or marker.
"""
from __future__ import annotations

import io as _io
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import DataError
from .runtime import atomic_write

#: Length units understood in file headers, as metres per unit.
LENGTH_UNITS = {
    "m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
    "cm": 1e-2, "centimeter": 1e-2, "centimeters": 1e-2, "centimetre": 1e-2, "centimetres": 1e-2,
    "mm": 1e-3, "millimeter": 1e-3, "millimeters": 1e-3, "millimetre": 1e-3, "millimetres": 1e-3,
}

#: Relative spread of the time steps below which a time column counts as uniformly sampled.
UNIFORM_TOLERANCE = 1e-3

AXES = ("x", "y", "z")


# --------------------------------------------------------------------------- helpers
def _length_scale(units, path, line=None, column=None):
    key = str(units).strip().lower()
    if key not in LENGTH_UNITS:
        raise DataError(
            f"unknown length units '{units}' (expected one of mm, cm, m)",
            path=path, line=line, column=column,
        )
    return LENGTH_UNITS[key]


def _read_text(path) -> str:
    """The text of ``path`` with ``\\n`` line ends; DataError if missing or empty."""
    p = Path(path)
    if not p.exists():
        raise DataError("file not found", path=p)
    if not p.is_file():
        raise DataError("not a file", path=p)
    raw = p.read_bytes()
    if not raw.strip():
        raise DataError("file is empty", path=p)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    if text.startswith("\ufeff"):   # byte-order mark (spreadsheets, Windows editors)
        text = text[1:]
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def _time_stats(time: np.ndarray):
    """(rate in Hz from the median step, whether the steps are uniform)."""
    if time.size < 2:
        return math.nan, True
    dt = np.diff(time)
    step = float(np.median(dt))
    uniform = bool(np.max(np.abs(dt - step)) <= UNIFORM_TOLERANCE * step)
    return float(f"{1.0 / step:.10g}"), uniform  # 10 digits: 1000.0, not 1000.0000000001


def _check_time(time: np.ndarray, path, first_line: int, label="time"):
    """Time must be finite and strictly increasing; name the first offending line."""
    bad = ~np.isfinite(time)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError("time is not a finite number", path=path, line=first_line + i, column=label)
    if time.size > 1:
        dt = np.diff(time)
        if (dt <= 0).any():
            i = int(np.flatnonzero(dt <= 0)[0]) + 1
            what = "is duplicated" if dt[i - 1] == 0 else "decreases"
            raise DataError(
                f"time {what} ({time[i]:.10g} s after {time[i - 1]:.10g} s); "
                "time must increase strictly",
                path=path, line=first_line + i, column=label,
            )


def _parse_table(body: str, path, first_line: int, labels: list, sep: str, allow_nan: bool):
    """Parse the numeric block of a file into a float array (rows, len(labels)).

    ``first_line`` is the 1-based file line number of the first row of ``body``. Rows with
    too few or too many values, blank lines, non-numeric and missing values raise DataError
    naming the line and the column label. With ``sep='\\t'`` empty fields are missing
    values and empty fields after the last column are ignored.
    """
    n = len(labels)
    lines = body.split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise DataError("the file has a header but no data rows", path=path, line=first_line)
    if sep == "\t":
        counts = np.array([line.count("\t") for line in lines]) + 1
    else:
        counts = np.array([len(line.split()) for line in lines])
    blank = np.array([not line.strip() for line in lines]) if (counts <= 1).any() else \
        np.zeros(len(lines), bool)
    if blank.any():
        raise DataError("blank line inside the data", path=path,
                        line=first_line + int(np.argmax(blank)))
    short = counts < n
    if short.any():
        i = int(np.argmax(short))
        raise DataError(f"row has {counts[i]} values, expected {n} (one per column label)",
                        path=path, line=first_line + i)
    for i in np.flatnonzero(counts > n):
        extra = lines[i].split("\t")[n:] if sep == "\t" else ["x"]
        if any(f.strip() for f in extra):
            n_values = len(lines[i].rstrip(" \t").split("\t")) if sep == "\t" else counts[i]
            raise DataError(f"row has {n_values} values, expected {n} (one per column label)",
                            path=path, line=first_line + int(i))
    width = int(max(counts.max(), n))
    try:
        df = pd.read_csv(
            _io.StringIO("\n".join(lines)), sep=sep, header=None, names=range(width),
            usecols=range(n), index_col=False, skip_blank_lines=False, engine="c",
            skipinitialspace=(sep == "\t"),
        )
    except (pd.errors.ParserError, ValueError) as exc:
        raise DataError(f"could not parse the data: {exc}", path=path, line=first_line) from None
    blank = df.isna().all(axis=1).to_numpy()
    if blank.any():
        i = int(np.flatnonzero(blank)[0])
        raise DataError("blank line inside the data", path=path, line=first_line + i)
    for k in range(n):
        col = df[k]
        if not pd.api.types.is_numeric_dtype(col):
            num = pd.to_numeric(col, errors="coerce")
            bad = (num.isna() & col.notna()).to_numpy()
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"value '{str(col.iloc[i]).strip()}' is not a number",
                path=path, line=first_line + i, column=labels[k],
            )
    values = df.to_numpy(dtype=float)
    if np.isinf(values).any():
        i, k = (int(v[0]) for v in np.nonzero(np.isinf(values)))
        raise DataError("value is infinite", path=path, line=first_line + i, column=labels[k])
    if not allow_nan and np.isnan(values).any():
        i, k = (int(v[0]) for v in np.nonzero(np.isnan(values)))
        count = int(np.isnan(values[:, k]).sum())
        raise DataError(
            f"missing value (empty field or NaN; {count} missing in this column); "
            "pass allow_nan=True to keep gaps as NaN",
            path=path, line=first_line + i, column=labels[k],
        )
    return values


def _format_block(time, values, fmt, frames=None, nan_text="") -> str:
    """Tab-separated text rows: [frame], time, values (NaN written as ``nan_text``)."""
    parts = []
    if frames is not None:
        parts.append(np.char.mod("%d", np.asarray(frames)).reshape(-1, 1))
    parts.append(np.char.mod("%.10g", time).reshape(-1, 1))
    if values.size:
        cells = np.char.mod(fmt, values)
        cells[np.isnan(values)] = nan_text
        parts.append(cells)
    table = np.hstack(parts) if len(parts) > 1 else parts[0]
    return "\n".join("\t".join(row) for row in table.tolist()) + "\n"


def _frame_for_writing(df, path, what):
    if not isinstance(df, pd.DataFrame):
        raise DataError(f"{what} must be a pandas DataFrame, got {type(df).__name__}", path=path)
    if len(df) == 0:
        raise DataError(f"refusing to write an empty {what} (no rows)", path=path)
    try:
        time = np.asarray(df.index, dtype=float)
    except (TypeError, ValueError):
        raise DataError("the index must be time in seconds (numbers)", path=path) from None
    bad = ~np.isfinite(time)
    if bad.any():
        raise DataError(f"time index holds a non-finite value at row {int(np.flatnonzero(bad)[0])}",
                        path=path)
    if time.size > 1 and (np.diff(time) <= 0).any():
        i = int(np.flatnonzero(np.diff(time) <= 0)[0]) + 1
        raise DataError(f"time index does not increase strictly at row {i} ({time[i]:.10g} s)",
                        path=path)
    try:
        values = df.to_numpy(dtype=float)
    except (TypeError, ValueError):
        raise DataError(f"{what} holds non-numeric values", path=path) from None
    return time, values


def _check_nan_for_writing(values, time, labels, path, allow_nan):
    if np.isinf(values).any():
        i, k = (int(v[0]) for v in np.nonzero(np.isinf(values)))
        raise DataError(f"infinite value at time {time[i]:.10g} s", path=path, column=labels[k])
    if not allow_nan and np.isnan(values).any():
        i, k = (int(v[0]) for v in np.nonzero(np.isnan(values)))
        raise DataError(
            f"NaN at time {time[i]:.10g} s (pass allow_nan=True to write gaps as empty fields)",
            path=path, column=labels[k],
        )


# --------------------------------------------------------------------------- TRC
_TRC_REQUIRED = ("DataRate", "NumFrames", "NumMarkers", "Units")


def read_trc(path, *, gaps="warn", strict=False) -> pd.DataFrame:
    """Read an OpenSim/Motion Analysis ``.trc`` marker file.

    Returns a DataFrame indexed by time (s) with MultiIndex columns ``(marker, axis)``,
    axis in ``'x', 'y', 'z'``, in metres (converted from the file's ``Units``: mm, cm, m).
    ``attrs``: ``rate`` (DataRate, Hz), ``camera_rate``, ``units`` ('m'),
    ``original_units``, ``uniform`` (time steps constant), ``source``, ``header``.

    Gaps: a marker missing in a frame (its three fields empty or NaN, as OpenSim writes
    it) is kept as NaN with ``gaps='warn'`` (default: a warning names the markers and the
    first missing frame; ``attrs['gaps']`` maps marker -> number of missing frames),
    ``gaps='keep'`` (same, no warning) or raises DataError with ``gaps='raise'``. A marker
    with only some of x, y, z missing is a malformed row and always raises DataError.

    ``NumFrames`` different from the rows present warns (OpenSim ignores it, and real
    files, including the sample subject's, often carry the count of the trial they were
    cut from); with ``strict=True`` it raises DataError.
    """
    if gaps not in ("warn", "keep", "raise"):
        raise ValueError(f"gaps must be 'warn', 'keep' or 'raise', got {gaps!r}")
    text = _read_text(path)
    lines = text.split("\n", 5)
    if not lines[0].startswith("PathFileType"):
        raise DataError("not a TRC file: the first line must start with 'PathFileType'",
                        path=path, line=1)
    if len(lines) < 6:
        raise DataError("TRC header is incomplete (needs 5 header lines and data)",
                        path=path, line=len(lines))
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    while keys and not keys[-1]:
        keys.pop()
    header = {}
    for j, key in enumerate(keys):
        if not key:
            continue
        header[key] = vals[j] if j < len(vals) else ""
    for key in _TRC_REQUIRED:
        if key not in header:
            raise DataError(f"TRC header has no '{key}' key", path=path, line=2)
        if header[key] == "":
            raise DataError(f"TRC header has no value for '{key}'", path=path, line=3, column=key)

    def number(key, kind=float):
        try:
            v = float(header[key])
        except ValueError:
            raise DataError(f"value '{header[key]}' is not a number", path=path, line=3,
                            column=key) from None
        if not np.isfinite(v):
            raise DataError(f"value '{header[key]}' is not a finite number", path=path,
                            line=3, column=key)
        if kind is int and v != int(v):
            raise DataError(f"value '{header[key]}' is not a whole number", path=path, line=3,
                            column=key)
        return kind(v)

    rate = number("DataRate")
    if not rate > 0:
        raise DataError(f"DataRate must be positive, got {header['DataRate']}", path=path,
                        line=3, column="DataRate")
    camera_rate = number("CameraRate") if header.get("CameraRate") else rate
    num_frames = number("NumFrames", int)
    num_markers = number("NumMarkers", int)
    original_units = header["Units"]
    scale = _length_scale(original_units, path, line=3, column="Units")

    fields = lines[3].split("\t")
    first_two = [f.strip().lower() for f in fields[:2]]
    if first_two != ["frame#", "time"]:
        raise DataError("the 4th line must start with 'Frame#' and 'Time'", path=path, line=4)
    markers = []
    for j, name in enumerate(fields[2:]):
        name = name.strip()
        if not name:
            continue
        if j % 3 != 0:
            raise DataError(f"marker label '{name}' is not aligned with its X column "
                            "(labels must be 3 fields apart)", path=path, line=4, column=name)
        if name in markers:
            raise DataError("marker label appears twice", path=path, line=4, column=name)
        markers.append(name)
    if len(markers) != num_markers:
        raise DataError(f"NumMarkers is {num_markers} but the 4th line names {len(markers)} "
                        "markers",
                        path=path, line=3, column="NumMarkers")

    # line 5 holds X1 Y1 Z1 ...; then optional blank line(s) before the data
    rest = lines[5]
    first_line = 6
    while True:
        head, sep, tail = rest.partition("\n")
        if head.strip() or not sep:
            break
        rest = tail
        first_line += 1
    body = rest
    labels = ["Frame#", "Time"] + [f"{m}/{a}" for m in markers for a in AXES]
    values = _parse_table(body, path, first_line, labels, "\t", allow_nan=True)
    for k, label in enumerate(labels[:2]):
        missing = np.isnan(values[:, k])
        if missing.any():
            raise DataError("missing value", path=path, line=first_line + int(np.argmax(missing)),
                            column=label)
    time = values[:, 1]
    _check_time(time, path, first_line, "Time")
    if len(time) != num_frames:
        message = f"NumFrames is {num_frames} but the file has {len(time)} data rows"
        if strict:
            raise DataError(message, path=path, line=3, column="NumFrames")
        warnings.warn(f"{path}: {message} (the rows are used)", stacklevel=2)
    coords = values[:, 2:].reshape(len(time), len(markers), 3)
    missing = np.isnan(coords)
    partial = missing.any(axis=2) & ~missing.all(axis=2)
    if partial.any():
        i, j = (int(v[0]) for v in np.nonzero(partial))
        axis = AXES[int(np.argmax(missing[i, j]))]
        raise DataError(f"marker has some but not all of x, y, z (missing {axis})",
                        path=path, line=first_line + i, column=markers[j])
    gap_frames = missing.all(axis=2)
    gap_counts = {m: int(c) for m, c in zip(markers, gap_frames.sum(axis=0)) if c}
    if gap_counts:
        j = next(k for k, m in enumerate(markers) if m in gap_counts)
        i = int(np.argmax(gap_frames[:, j]))
        message = (f"{len(gap_counts)} marker(s) have gaps: "
                   + ", ".join(f"{m} ({c} frames)" for m, c in gap_counts.items()))
        if gaps == "raise":
            raise DataError(f"marker is missing (empty or NaN); {message}",
                            path=path, line=first_line + i, column=markers[j])
        if gaps == "warn":
            warnings.warn(f"{path}: {message}; first at line {first_line + i} ({markers[j]}); "
                          "kept as NaN", stacklevel=2)
    columns = pd.MultiIndex.from_product([markers, AXES], names=["marker", "axis"])
    df = pd.DataFrame(values[:, 2:] * scale, index=pd.Index(time, name="time"), columns=columns)
    _, uniform = _time_stats(time)
    df.attrs.update(
        rate=rate, camera_rate=camera_rate, units="m", original_units=original_units,
        uniform=uniform, source=str(path), header=header, gaps=gap_counts,
    )
    return df


def write_trc(path, df: pd.DataFrame, units="mm", rate=None, *, allow_nan=False) -> Path:
    """Write marker trajectories (metres, columns ``(marker, 'x'|'y'|'z')``) as a ``.trc``.

    ``units`` is the unit written to the file (``'mm'``, ``'cm'`` or ``'m'``); values are
    converted from metres. ``rate`` (Hz) defaults to ``df.attrs['rate']``, else to the
    reciprocal of the median time step. NaN raises DataError unless ``allow_nan=True``
    (then it is written as empty fields, OpenSim's convention for a missing marker).
    """
    path = Path(path)
    scale = _length_scale(units, path)
    if not isinstance(df, pd.DataFrame) or not isinstance(df.columns, pd.MultiIndex) \
            or df.columns.nlevels != 2:
        raise DataError("marker data need MultiIndex columns (marker, 'x'|'y'|'z')", path=path)
    markers = list(dict.fromkeys(df.columns.get_level_values(0)))
    expected = pd.MultiIndex.from_product([markers, AXES])
    if list(df.columns) != list(expected):
        raise DataError("marker columns must be (marker, 'x'), (marker, 'y'), (marker, 'z') "
                        "for each marker in turn", path=path)
    for m in markers:
        if not isinstance(m, str) or not m.strip() or re.search(r"\s", m):
            raise DataError("marker names must be non-empty and free of whitespace",
                            path=path, column=str(m))
    time, values = _frame_for_writing(df, path, "marker data")
    _check_nan_for_writing(values, time, [f"{c[0]}/{c[1]}" for c in df.columns], path, allow_nan)
    if rate is None:
        rate = df.attrs.get("rate")
    if rate is None or not np.isfinite(rate):
        rate, _ = _time_stats(time)
    if not (rate is not None and np.isfinite(rate) and rate > 0):
        raise DataError("cannot tell the sampling rate (one row and no rate given)", path=path)
    n, m = len(time), len(markers)
    rate_text = f"{float(rate):.10g}"
    head = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame"
        "\tOrigNumFrames",
        f"{rate_text}\t{rate_text}\t{n}\t{m}\t{units}\t{rate_text}\t1\t{n}",
        "Frame#\tTime\t" + "\t".join(f"{name}\t\t" for name in markers),
        "\t\t" + "\t".join(f"X{k}\tY{k}\tZ{k}" for k in range(1, m + 1)),
        "",
    ]
    with atomic_write(path) as fh:
        fh.write("\n".join(head) + "\n")
        fh.write(_format_block(time, values / scale, "%.12g", frames=np.arange(1, n + 1)))
    return path


# --------------------------------------------------------------------------- STO / MOT
_SIMM_KEYS = {"datacolumns", "datarows", "range", "name", "wndata"}


def _parse_storage_header(lines, path):
    """Header dict and the index of the 'endheader' line."""
    header = {}
    description = []
    end = None
    for i, raw in enumerate(lines):
        s = raw.strip()
        if s.lower() == "endheader":
            end = i
            break
        if not s:
            continue
        if "=" in s:
            key, value = s.split("=", 1)
            header[key.strip()] = value.strip()
        elif i == 0:
            header["name"] = s
        else:
            token, _, value = s.partition(" ")
            if token.lower() in _SIMM_KEYS:
                header[token.lower()] = value.strip()
            else:
                description.append(s)
    if end is None:
        raise DataError("no 'endheader' line: not an OpenSim storage (.sto/.mot) file", path=path)
    if description:
        header["description"] = "\n".join(description)
    return header, end


def _header_int(header, key, path, lines):
    value = header[key]
    line = next((i + 1 for i, raw in enumerate(lines) if raw.strip().startswith(key)), None)
    try:
        v = float(value)
        if v != int(v) or v < 0:
            raise ValueError
    except (ValueError, OverflowError):        # OverflowError: inf, 1e400
        raise DataError(f"'{key}' must be a non-negative whole number, got '{value}'",
                        path=path, line=line, column=key) from None
    return int(v), line


def read_storage(path, model=None, to_radians=False, *, allow_nan=False,
                 strict=False) -> pd.DataFrame:
    """Read an OpenSim storage file (``.sto``, ``.mot``) into a DataFrame indexed by time (s).

    Header styles: version 1 (name line, ``version=1``, ``nRows``, ``nColumns``,
    ``inDegrees``, ``endheader``), version 3 (``key=value`` lines such as
    ``DataType=double``, ``version=3``) and old headers without a version (including SIMM's
    ``datacolumns N`` / ``datarows N``). ``nColumns`` must match the column labels; an
    ``nRows`` different from the rows present warns (all rows are read, as
    TimeSeriesTable does; opensim.Storage would stop after nRows) and raises DataError
    with ``strict=True``. Time must increase strictly; NaN values raise DataError unless
    ``allow_nan=True``.

    ``attrs``: ``rate`` (Hz, reciprocal of the median time step), ``uniform`` (all steps
    within 0.1 % of the median), ``in_degrees`` (as the file says; False when it says
    nothing), ``source``, ``header`` (dict of the header's key=value entries).

    ``to_radians=True`` needs ``model`` (path to the .osim): when the file is in degrees the
    columns of the model's *rotational* coordinates (OpenSim motion type Rotational, the
    same set OpenSim converts; coupled coordinates are left alone, as OpenSim's writers
    store them unconverted) are multiplied by pi/180 and ``attrs['in_degrees']`` becomes
    False; ``attrs['converted_columns']`` lists them.
    """
    text = _read_text(path)
    # header lines are few: split only the part up to endheader (case-insensitive)
    match = re.search(r"^[ \t]*endheader[ \t]*$", text, flags=re.M | re.I)
    if match is None:
        raise DataError("no 'endheader' line: not an OpenSim storage (.sto/.mot) file", path=path)
    head_lines = text[: match.start()].split("\n")[:-1] + ["endheader"]
    header, end = _parse_storage_header(head_lines, path)
    after = text[match.end():].lstrip(" \t")
    after = after[1:] if after.startswith("\n") else after
    labels_line_no = end + 2
    # skip blank lines between endheader and the column labels
    while after.startswith("\n") or (after and not after.partition("\n")[0].strip()):
        after = after.partition("\n")[2]
        labels_line_no += 1
        if not after:
            break
    label_text, _, body = after.partition("\n")
    label_text = label_text.rstrip(" \t")
    if not label_text.strip():
        raise DataError("no column labels after 'endheader'", path=path, line=labels_line_no)
    sep = "\t" if "\t" in label_text else r"\s+"
    labels = [s.strip() for s in (label_text.split("\t") if sep == "\t" else label_text.split())]
    for j, lab in enumerate(labels):
        if not lab:
            raise DataError(f"column {j + 1} has an empty label", path=path, line=labels_line_no)
    seen = set()
    for lab in labels:
        if lab in seen:
            raise DataError("column label appears twice", path=path, line=labels_line_no,
                            column=lab)
        seen.add(lab)
    if len(labels) < 1:
        raise DataError("no columns", path=path, line=labels_line_no)

    version = header.get("version")
    if version is not None and version not in ("1", "2", "3"):
        raise DataError(f"unknown storage version '{version}'", path=path, column="version")
    for key in ("nColumns", "datacolumns"):
        if key in header:
            n_cols, line = _header_int(header, key, path, head_lines)
            if n_cols != len(labels):
                raise DataError(f"{key}={n_cols} but the file has {len(labels)} column labels",
                                path=path, line=line, column=key)

    in_degrees = False
    if "inDegrees" in header:
        flag = header["inDegrees"].strip().lower()
        if flag not in ("yes", "no", "true", "false"):
            line = next(i + 1 for i, r in enumerate(head_lines)
                        if r.strip().startswith("inDegrees"))
            raise DataError(f"inDegrees must be 'yes' or 'no', got '{header['inDegrees']}'",
                            path=path, line=line, column="inDegrees")
        in_degrees = flag in ("yes", "true")

    first_line = labels_line_no + 1
    values = _parse_table(body, path, first_line, labels, sep, allow_nan)
    for key in ("nRows", "datarows"):
        if key in header:
            n_rows, line = _header_int(header, key, path, head_lines)
            if n_rows != values.shape[0]:
                message = f"{key}={n_rows} but the file has {values.shape[0]} data rows"
                if strict:
                    raise DataError(message, path=path, line=line, column=key)
                warnings.warn(f"{path}, line {line}: {message} (all rows are read)", stacklevel=2)
    time = values[:, 0]
    _check_time(time, path, first_line, labels[0])
    df = pd.DataFrame(values[:, 1:], index=pd.Index(time, name="time"), columns=labels[1:])
    rate, uniform = _time_stats(time)
    df.attrs.update(rate=rate, uniform=uniform, in_degrees=in_degrees, source=str(path),
                    header=header)
    if to_radians:
        if model is None:
            raise DataError("to_radians=True needs the model (model='path/to/model.osim') "
                            "to know which columns are rotational coordinates", path=path)
        converted = []
        if in_degrees:
            converted = rotational_columns(model, df.columns)
            df[converted] = df[converted].to_numpy() * (np.pi / 180.0)
        df.attrs["in_degrees"] = False
        df.attrs["converted_columns"] = converted
    return df


def rotational_columns(model, columns) -> list:
    """Columns that hold a rotational coordinate of ``model`` (.osim path).

    A column matches a coordinate by its name (``hip_flexion_r``) or by its state path
    (``/jointset/hip_r/hip_flexion_r/value`` or ``.../speed``). Runs OpenSim's
    ``model_info`` in the worker process.
    """
    from .opensim_bridge import call

    info = call("model_info", str(model))
    rotational = {c["name"] for c in info["coordinates"] if c["motion_type"] == "rotational"}
    out = []
    for col in columns:
        name = str(col)
        parts = name.split("/")
        if name in rotational or (len(parts) >= 3 and parts[-1] in ("value", "speed")
                                  and parts[-2] in rotational):
            out.append(col)
    return out


def write_storage(path, df: pd.DataFrame, in_degrees=False, name=None, *,
                  allow_nan=False) -> Path:
    """Write ``df`` (index: time in s) as a version-1 OpenSim storage file (.sto/.mot).

    The header is ``name``, ``version=1``, ``nRows``, ``nColumns`` (time included),
    ``inDegrees=yes|no`` and ``endheader``; opensim.Storage and opensim.TimeSeriesTable
    both read it. Values are written as they are: ``in_degrees`` only declares their unit.
    If ``df.attrs['in_degrees']`` exists and contradicts ``in_degrees`` the write is
    refused (DataError), to stop radians from being labelled degrees or the reverse.
    """
    path = Path(path)
    if not isinstance(df, pd.DataFrame):
        raise DataError(f"data must be a pandas DataFrame, got {type(df).__name__}", path=path)
    if isinstance(df.columns, pd.MultiIndex):
        raise DataError("storage files need flat column labels (got MultiIndex columns)",
                        path=path)
    labels = [str(c) for c in df.columns]
    seen = set()
    for lab in labels:
        if not lab or re.search(r"\s", lab):
            raise DataError("column labels must be non-empty and free of whitespace",
                            path=path, column=lab)
        if lab in seen:
            raise DataError("column label appears twice", path=path, column=lab)
        seen.add(lab)
    if "in_degrees" in df.attrs and bool(df.attrs["in_degrees"]) != bool(in_degrees):
        raise DataError(
            f"data are marked in_degrees={bool(df.attrs['in_degrees'])} but in_degrees="
            f"{bool(in_degrees)} was asked; convert the values or pass the matching flag",
            path=path,
        )
    time, values = _frame_for_writing(df, path, "data")
    _check_nan_for_writing(values, time, labels, path, allow_nan)
    title = name if name is not None else path.stem
    if "\n" in str(title) or "=" in str(title):
        raise DataError("the name line must be one line without '='", path=path)
    head = [
        str(title),
        "version=1",
        f"nRows={len(time)}",
        f"nColumns={len(labels) + 1}",
        f"inDegrees={'yes' if in_degrees else 'no'}",
        "endheader",
        "\t".join(["time"] + labels),
    ]
    with atomic_write(path) as fh:
        fh.write("\n".join(head) + "\n")
        fh.write(_format_block(time, values, "%.15g", nan_text="NaN"))
    return path


# --------------------------------------------------------------------------- C3D
#: Force-platform columns of :func:`read_c3d`, in this order.
FORCE_COLUMNS = ("force_x", "force_y", "force_z", "moment_x", "moment_y", "moment_z",
                 "cop_x", "cop_y", "cop_z")

_MOMENT_UNITS = {"nmm": 1e-3, "n.mm": 1e-3, "n*mm": 1e-3, "n·mm": 1e-3, "nm": 1.0, "n.m": 1.0,
                 "n*m": 1.0, "n·m": 1.0}


@dataclass
class C3DData:
    """What :func:`read_c3d` returns (also readable as a dict: ``data['markers']``).

    - ``markers``: like :func:`read_trc` (metres, MultiIndex (marker, axis)).
    - ``analogs``: every analog channel (EMG, force-plate channels ...) indexed by time at
      the analog rate, in the channel's units (``attrs['channel_units']``), in physical
      units as ezc3d returns them (ANALOG scale and offset applied).
    - ``forces``: one DataFrame per force platform at the analog rate, columns
      :data:`FORCE_COLUMNS`: the ground reaction force on the subject (N, lab frame), the
      moment about the point of application (N m; the free moment, along the platform
      normal) and that point, the centre of pressure on the platform surface (m, lab frame).
      In frames whose normal force is below ``cop_min_force`` the point is the centre of
      the platform surface and the moment is the full moment about it (same wrench).
    """

    markers: pd.DataFrame
    analogs: pd.DataFrame
    forces: list
    point_rate: float
    analog_rate: float
    source: str
    platforms: list = field(default_factory=list)

    def __getitem__(self, key):
        return getattr(self, key)

    def keys(self):
        return ["markers", "analogs", "forces", "point_rate", "analog_rate", "source", "platforms"]


def _param(params, group, name, default=None):
    try:
        return params[group][name]["value"]
    except KeyError:
        return default


def _labels(params, group):
    out = list(_param(params, group, "LABELS", []) or [])
    k = 2
    while _param(params, group, f"LABELS{k}") is not None:
        out += list(_param(params, group, f"LABELS{k}"))
        k += 1
    return [str(s).strip() for s in out]


def _platform_frame(corners):
    """Rotation (columns: platform x, y, z in the lab) and surface centre from 4 corners."""
    c1, c2, c3, c4 = corners
    x = (c1 - c2) + (c4 - c3)
    y = (c1 - c4) + (c2 - c3)
    x = x / np.linalg.norm(x)
    z = np.cross(x, y)
    z = z / np.linalg.norm(z)
    y = np.cross(z, x)
    return np.column_stack([x, y, z]), corners.mean(axis=0)


def platform_wrench(kind, channels, corners, origin, cal_matrix=None, cop_min_force=20.0):
    """Ground reaction of one force platform in the lab frame (SI units).

    ``kind``: C3D platform TYPE 2 (channels Fx Fy Fz Mx My Mz about the transducer origin),
    4 (the same through ``cal_matrix``, 6x6, applied to the channels) or 3 (Kistler: fx12
    fx34 fy14 fy23 fz1 fz2 fz3 fz4 with ``origin`` = (a, b, surface depth)).
    ``channels``: (n, 6 or 8) in N and N m. ``corners``: (4, 3) lab positions (m) in C3D
    quadrant order (+x+y, -x+y, -x-y, +x-y of the platform frame). ``origin`` (m, platform
    frame): for types 2/4 the vector from the transducer origin to the centre of the
    working surface (z negative on a z-down plate), as the C3D standard defines it.

    Method: the load on the plate (F, M about the transducer origin, platform frame) is
    moved to the surface centre, M_c = M - origin x F; the centre of pressure on the
    surface plane is x = -M_c,y / F_z, y = M_c,x / F_z and the free moment is
    T_z = M_c,z - (x F_y - y F_x). The reaction on the subject is minus the load.
    Returns an (n, 9) array in :data:`FORCE_COLUMNS` order.
    """
    channels = np.asarray(channels, dtype=float)
    origin = np.asarray(origin, dtype=float)
    if kind in (2, 4):
        if kind == 4:
            channels = channels @ np.asarray(cal_matrix, dtype=float).T
        force, moment = channels[:, :3], channels[:, 3:6]
        offset = origin
    elif kind == 3:
        fx12, fx34, fy14, fy23, fz1, fz2, fz3, fz4 = channels.T
        a, b = origin[0], origin[1]
        force = np.column_stack([fx12 + fx34, fy14 + fy23, fz1 + fz2 + fz3 + fz4])
        moment = np.column_stack([
            b * (fz1 + fz2 - fz3 - fz4),
            a * (-fz1 + fz2 + fz3 - fz4),
            b * (-fx12 + fx34) + a * (fy14 - fy23),
        ])
        offset = np.array([0.0, 0.0, origin[2]])
    else:
        raise ValueError(f"force platform type {kind} is not supported (types 2, 3, 4 are)")
    m_centre = moment - np.cross(offset, force)
    fz = force[:, 2]
    loaded = np.abs(fz) >= cop_min_force
    safe = np.where(loaded, fz, 1.0)
    cop = np.zeros_like(force)
    cop[:, 0] = np.where(loaded, -m_centre[:, 1] / safe, 0.0)
    cop[:, 1] = np.where(loaded, m_centre[:, 0] / safe, 0.0)
    free = np.zeros_like(force)
    free[:, 2] = m_centre[:, 2] - (cop[:, 0] * force[:, 1] - cop[:, 1] * force[:, 0])
    moment_at_point = np.where(loaded[:, None], free, m_centre)
    rotation, centre = _platform_frame(np.asarray(corners, dtype=float))
    out = np.empty((len(force), 9))
    out[:, 0:3] = -(force @ rotation.T)
    out[:, 3:6] = -(moment_at_point @ rotation.T)
    out[:, 6:9] = centre + cop @ rotation.T
    return out


def read_c3d(path, *, gaps="warn", cop_min_force=20.0) -> C3DData:
    """Read a C3D file through ezc3d: markers, analog channels and force platforms.

    Marker positions are converted from POINT:UNITS to metres; points listed as model
    outputs (POINT:ANGLES, FORCES, MOMENTS, POWERS, SCALARS) are left out. ``gaps``
    handles missing markers as in :func:`read_trc`. Marker time is
    ``(first_frame + i) / point_rate`` and analog time starts at the same instant.
    Force platforms of C3D types 2, 3 and 4 are reduced with :func:`platform_wrench`
    (platform lengths in POINT:UNITS, moment channels in their ANALOG:UNITS, N mm or N m;
    without units they are taken as N times POINT:UNITS).
    """
    import ezc3d

    from .c3d_format import check_structure

    if gaps not in ("warn", "keep", "raise"):
        raise ValueError(f"gaps must be 'warn', 'keep' or 'raise', got {gaps!r}")
    p = Path(path)
    if not p.is_file():
        raise DataError("file not found", path=p)
    if p.stat().st_size == 0:
        raise DataError("file is empty", path=p)
    check_structure(p)              # ezc3d crashes the process on some corrupt headers
    try:
        c3d = ezc3d.c3d(str(p))
    except Exception as exc:  # ezc3d raises RuntimeError/ValueError/IOError on bad files
        raise DataError(f"not a readable C3D file ({exc})", path=p) from None
    params = c3d["parameters"]
    point_rate = float(_param(params, "POINT", "RATE", [0])[0])
    if not point_rate > 0:
        raise DataError("POINT:RATE is missing or not positive", path=p, column="POINT:RATE")
    first_frame = int(c3d["header"]["points"]["first_frame"])
    t0 = first_frame / point_rate

    # markers
    labels = _labels(params, "POINT")
    points = c3d["data"]["points"]
    if len(labels) != points.shape[1]:
        raise DataError(f"POINT:LABELS names {len(labels)} points but the file holds "
                        f"{points.shape[1]}", path=p, column="POINT:LABELS")
    units = _param(params, "POINT", "UNITS", ["mm"])
    units = str(units[0]).strip() if len(units) else "mm"
    scale = _length_scale(units, p, column="POINT:UNITS")
    derived = set()
    for group in ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS"):
        derived |= {str(s).strip() for s in (_param(params, "POINT", group, []) or [])}
    keep = [j for j, lab in enumerate(labels) if lab not in derived]
    names = [labels[j] for j in keep]
    dup = next((n for k, n in enumerate(names) if n in names[:k]), None)
    if dup is not None:
        raise DataError("point label appears twice", path=p, column=dup)
    n_frames = points.shape[2]
    time = t0 + np.arange(n_frames) / point_rate
    xyz = np.transpose(points[:3, keep, :], (2, 1, 0)) * scale  # (frames, markers, 3)
    missing = np.isnan(xyz).any(axis=2)
    residuals = c3d["data"].get("meta_points", {}).get("residuals")
    if residuals is not None and np.shape(residuals)[1:] == (len(labels), n_frames):
        missing |= (np.asarray(residuals)[0, keep, :] < 0).T
    gap_counts = {n: int(c) for n, c in zip(names, missing.sum(axis=0)) if c}
    if gap_counts:
        j = next(k for k, n in enumerate(names) if n in gap_counts)
        i = int(np.argmax(missing[:, j]))
        message = (f"{len(gap_counts)} marker(s) have gaps: "
                   + ", ".join(f"{m} ({c} frames)" for m, c in gap_counts.items()))
        if gaps == "raise":
            raise DataError(f"marker is missing from frame {first_frame + i + 1} "
                            f"(t = {time[i]:.6g} s); {message}", path=p, column=names[j])
        if gaps == "warn":
            warnings.warn(f"{p}: {message}; kept as NaN", stacklevel=2)
        xyz[missing] = np.nan
    columns = pd.MultiIndex.from_product([names, AXES], names=["marker", "axis"])
    markers = pd.DataFrame(xyz.reshape(n_frames, -1), index=pd.Index(time, name="time"),
                           columns=columns)
    markers.attrs.update(rate=point_rate, units="m", original_units=units, uniform=True,
                         source=str(p), gaps=gap_counts)

    # analogs
    analog_labels = _labels(params, "ANALOG")
    analog = c3d["data"]["analogs"][0]
    analog_rate = float(_param(params, "ANALOG", "RATE", [0])[0] or 0.0)
    if len(analog_labels) != analog.shape[0]:          # also labels of channels not held
        raise DataError(f"ANALOG:LABELS names {len(analog_labels)} channels but the file holds "
                        f"{analog.shape[0]}", path=p, column="ANALOG:LABELS")
    dup = next((n for k, n in enumerate(analog_labels) if n in analog_labels[:k]), None)
    if dup is not None:
        raise DataError("analog label appears twice", path=p, column=dup)
    analog_units = [str(u).strip() for u in (_param(params, "ANALOG", "UNITS", []) or [])]
    analog_units += [""] * (len(analog_labels) - len(analog_units))
    if analog.shape[0] and not analog_rate > 0:
        raise DataError("ANALOG:RATE is missing or not positive", path=p, column="ANALOG:RATE")
    if not analog.shape[0]:                           # no analog channels: no samples
        analog = np.zeros((0, 0))
    analog_time = t0 + np.arange(analog.shape[1]) / analog_rate if analog.shape[0] else \
        np.zeros(0)
    analogs = pd.DataFrame(analog.T.copy(), index=pd.Index(analog_time, name="time"),
                           columns=analog_labels)
    analogs.attrs.update(rate=analog_rate, channel_units=dict(zip(analog_labels, analog_units)),
                         source=str(p))

    # force platforms
    forces, platforms = [], []
    used = _param(params, "FORCE_PLATFORM", "USED", [0])
    used = int(np.asarray(used).ravel()[0]) if np.asarray(used).size else 0
    if used:
        types = np.asarray(_param(params, "FORCE_PLATFORM", "TYPE", [])).ravel()
        chan = np.asarray(_param(params, "FORCE_PLATFORM", "CHANNEL", []))
        corners = np.asarray(_param(params, "FORCE_PLATFORM", "CORNERS", []), dtype=float)
        origin = np.asarray(_param(params, "FORCE_PLATFORM", "ORIGIN", []), dtype=float)
        cal = np.asarray(_param(params, "FORCE_PLATFORM", "CAL_MATRIX", []), dtype=float)
        if chan.ndim == 1:
            chan = chan.reshape(-1, 1)
        if corners.ndim == 2:
            corners = corners.reshape(3, 4, 1)
        if origin.ndim == 1:
            origin = origin.reshape(3, 1)
        for key, count in (("TYPE", types.size), ("CHANNEL", chan.shape[-1] if chan.size else 0),
                           ("CORNERS", corners.shape[-1] if corners.size else 0),
                           ("ORIGIN", origin.shape[-1] if origin.size else 0)):
            if count < used:
                raise DataError(f"FORCE_PLATFORM:{key} has {count} entries but USED={used}",
                                path=p, column=f"FORCE_PLATFORM:{key}")
        for k in range(used):
            kind = int(types[k])
            n_ch = {2: 6, 4: 6, 3: 8}.get(kind)
            if n_ch is None:
                raise DataError(f"force platform {k + 1} has TYPE {kind}; supported types are "
                                "2, 3 and 4", path=p, column="FORCE_PLATFORM:TYPE")
            idx = [int(v) - 1 for v in chan[:n_ch, k]]
            if len(idx) < n_ch or min(idx) < 0 or max(idx) >= analog.shape[0]:
                raise DataError(f"force platform {k + 1}: CHANNEL refers to analog channels "
                                f"{[i + 1 for i in idx]} but the file has {analog.shape[0]}",
                                path=p, column="FORCE_PLATFORM:CHANNEL")
            raw = analog[idx, :].T.copy()
            if kind == 4:  # calibrate here so that the moment units below apply after it
                if cal.size < 36 * (k + 1):
                    raise DataError(f"force platform {k + 1} is TYPE 4 but CAL_MATRIX is missing",
                                    path=p, column="FORCE_PLATFORM:CAL_MATRIX")
                raw = raw @ cal.reshape(6, 6, -1)[:, :, k].T
            if kind in (2, 4):
                for c in range(3, 6):
                    unit = analog_units[idx[c]].lower().replace(" ", "")
                    if unit in _MOMENT_UNITS:
                        raw[:, c] *= _MOMENT_UNITS[unit]
                    elif unit == "" or kind == 4:
                        raw[:, c] *= scale
                    else:
                        raise DataError(f"unknown moment units '{analog_units[idx[c]]}' "
                                        "(expected Nmm or Nm)", path=p,
                                        column=analog_labels[idx[c]])
            plate_corners = corners[:, :, k].T * scale
            wrench = platform_wrench(2 if kind == 4 else kind, raw, plate_corners,
                                     origin[:, k] * scale, None, cop_min_force)
            df = pd.DataFrame(wrench, index=pd.Index(analog_time, name="time"),
                              columns=list(FORCE_COLUMNS))
            info = dict(number=k + 1, type=kind, corners=plate_corners.tolist(),
                        origin=(origin[:, k] * scale).tolist(),
                        channels=[analog_labels[i] for i in idx])
            df.attrs.update(rate=analog_rate, units=dict(force="N", moment="N m", cop="m"),
                            frame="lab", cop_min_force=cop_min_force, source=str(p),
                            platform=info)
            forces.append(df)
            platforms.append(info)
    return C3DData(markers=markers, analogs=analogs, forces=forces, point_rate=point_rate,
                   analog_rate=analog_rate, source=str(p), platforms=platforms)


def read_table(path) -> pd.DataFrame:
    """:func:`read_storage` of ``path``, with a DataError naming the file when it is missing."""
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", path=path)
    return read_storage(path)


def on_frames(df: pd.DataFrame, time, path) -> pd.DataFrame:
    """Rows of ``df`` (index = time, s) at ``time``: exact when the times agree, else linear
    interpolation; DataError naming ``path`` when ``df`` does not cover ``time``."""
    t = df.index.to_numpy(float)
    if len(t) == len(time) and np.allclose(t, time, atol=1e-6):
        return df.set_axis(pd.Index(time, name="time"))
    if time[0] < t[0] - 1e-6 or time[-1] > t[-1] + 1e-6:
        raise DataError(f"covers {t[0]:.4f}-{t[-1]:.4f} s but the cycle needs "
                        f"{time[0]:.4f}-{time[-1]:.4f} s", path=path)
    return pd.DataFrame({c: np.interp(time, t, df[c].to_numpy(float)) for c in df.columns},
                        index=pd.Index(time, name="time"))


def pick_columns(df: pd.DataFrame, names, path, suffixes=("",)) -> np.ndarray:
    """Columns ``name + suffix`` of ``df`` for each of ``names`` (the first suffix found), as
    an array (rows, names); DataError naming ``path`` and the missing column."""
    out = []
    for name in names:
        for suffix in suffixes:
            if name + suffix in df.columns:
                out.append(df[name + suffix].to_numpy(float))
                break
        else:
            raise DataError(f"no column for '{name}'", path=path, column=name)
    return np.column_stack(out)


def read_xml(path, what: str, error=DataError):
    """The root element of the XML file ``path`` (an OpenSim or NMSM Pipeline settings,
    model or external-loads file); ``error`` (an nmsm exception class) naming the file and
    ``what`` it should be when it is missing or not readable XML."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    try:
        return ET.parse(path).getroot()
    except FileNotFoundError:
        raise error(f"{path}: {what} not found") from None
    except ET.ParseError as exc:   # the parser's message ends "line L, column C"
        err = error(f"{path}: not a readable {what}: {exc}")
        err.path = str(path)
        err.line = exc.position[0] if getattr(exc, "position", None) else None
        raise err from None
    except (OSError, ValueError) as exc:   # unreadable, or a text encoding expat refuses
        raise error(f"{path}: not a readable {what}: {exc}") from None
