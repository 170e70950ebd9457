"""HDF5 results of one run: time series, event logs and snapshots, with units.

Layout (every dataset carries ``kind`` and ``units``; tables also ``columns``)::

    /                       attrs: format, format_version, created_utc,
                            run metadata (nested dicts flattened as 'a.b'),
                            scene_config (full TOML text)
    /<group>/<name>         series: (rows, ncols), chunked, resizable on axis 0
    /events/<name>          structured records, chunked, resizable
    /snapshots/000123       group, attrs step, time [s]; one dataset per array

Crash safety: appended rows are buffered in memory and written only by
``flush()`` (on demand, on every call once ``flush_every_s`` seconds have
passed since the last flush, after each snapshot and on close), each write
ending in an HDF5 flush. Between flushes the file is not touched, so a process
killed (even SIGKILL) outside a flush leaves a file holding every record
appended before the last flush. The 1.8 file format (superblock v2) is used on
purpose: later formats mark the file "open for write" and refuse to reopen it
after a crash until ``h5clear`` is run. SWMR is not used because it forbids
creating groups (snapshots) once started.
"""

import datetime
import os
import time
from dataclasses import dataclass

import h5py
import numpy as np

FORMAT = "dpdem_warp.results"
FORMAT_VERSION = 1
_CHUNK_BYTES = 1 << 16
_STR = h5py.string_dtype()


def _flatten(metadata, prefix=""):
    for key, value in metadata.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _attr_value(key, value):
    """Python metadata value -> something h5py stores as an attribute."""
    if isinstance(value, (str, bool, int, float, np.generic, np.ndarray)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, str) for v in value):
            return np.array(value, dtype=_STR)
        return np.asarray(value)
    raise TypeError(f"metadata {key!r}: {type(value).__name__} cannot be stored as an HDF5 attribute")


def _units_attr(units, names):
    if isinstance(units, str):
        return units
    units = list(units)
    if len(units) != len(names):
        raise ValueError(f"{len(units)} units for {len(names)} columns")
    return np.array(units, dtype=_STR)


class ResultsWriter:
    """Writes one run's results to ``path`` (overwritten).

    ``metadata``: run metadata (code version, device, dt [s], n_bodies, ...)
    stored as root attributes; ``scene_config_text``: the scene's TOML text.
    """

    def __init__(self, path, metadata: dict, scene_config_text: str, flush_every_s=5.0):
        self.path = os.fspath(path)
        self.flush_every_s = float(flush_every_s)
        self._file = h5py.File(self.path, "w", libver=("v108", "v108"))
        attrs = self._file.attrs
        attrs["format"] = FORMAT
        attrs["format_version"] = FORMAT_VERSION
        attrs["created_utc"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        for key, value in _flatten(metadata):
            attrs[key] = _attr_value(key, value)
        attrs["scene_config"] = scene_config_text
        self._tables = {}   # dataset path -> (row dtype, row shape)
        self._pending = {}  # dataset path -> list of row blocks not yet written
        self._flush_file()

    def _flush_file(self):
        self._file.flush()
        self._last_flush = time.monotonic()

    def _create_table(self, path, shape, dtype, kind, columns, units):
        row_bytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        ds = self._file.create_dataset(path, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                       chunks=(max(1, _CHUNK_BYTES // row_bytes), *shape))
        ds.attrs["kind"] = kind
        ds.attrs["columns"] = np.array(columns, dtype=_STR)
        ds.attrs["units"] = _units_attr(units, columns)
        self._flush_file()

    def declare_series(self, group, name, columns, units, dtype=np.float64):
        """Declare table ``group/name`` with ``columns`` and their ``units``
        (one string for all, or one per column, e.g. ['s', 'N', 'N*m'])."""
        path = f"{group.strip('/')}/{name}"
        self._create_table(path, (len(columns),), dtype, "series", list(columns), units)
        self._tables[path] = (np.dtype(dtype), (len(columns),))

    def append(self, group, name, rows):
        """Append rows (k, ncols) (or one row (ncols,)) to a declared series."""
        path = f"{group.strip('/')}/{name}"
        if path not in self._tables:
            raise KeyError(f"series {path!r} was not declared")
        dtype, row_shape = self._tables[path]
        rows = np.array(rows, dtype=dtype, ndmin=2)  # a copy: callers reuse buffers
        if rows.shape[1:] != row_shape:
            raise ValueError(f"{path}: rows of shape {rows.shape[1:]}, expected {row_shape}")
        self._pending.setdefault(path, []).append(rows)
        self._maybe_flush()

    def append_events(self, name, records, units=None):
        """Append structured ``records`` (e.g. breakage events t, bond, point,
        mode, x, y, z, sigma, tau) to ``events/<name>``. ``units`` (dict field
        -> unit, or list in field order) is required on the first call."""
        path = f"events/{name}"
        records = np.array(records, ndmin=1)
        if records.dtype.names is None:
            raise TypeError("events must be a structured array")
        if path not in self._tables:
            if units is None:
                raise ValueError(f"units needed for the fields of {path!r}")
            fields = list(records.dtype.names)
            if isinstance(units, dict):
                units = [units[f] for f in fields]
            self._create_table(path, (), records.dtype, "events", fields, units)
            self._tables[path] = (records.dtype, ())
        elif records.dtype != self._tables[path][0]:
            raise TypeError(f"{path}: dtype {records.dtype} differs from {self._tables[path][0]}")
        self._pending.setdefault(path, []).append(records)
        self._maybe_flush()

    def write_snapshot(self, step, time, arrays):
        """Write ``snapshots/<step:06d>`` with attrs step, time [s]; ``arrays``
        maps name -> (array, unit), e.g. {'positions': (x, 'm')}; then flush."""
        group = self._file.create_group(f"snapshots/{int(step):06d}")
        group.attrs["kind"] = "snapshot"
        group.attrs["step"] = int(step)
        group.attrs["time"] = float(time)
        group.attrs["time_units"] = "s"
        for name, (array, unit) in arrays.items():
            group.create_dataset(name, data=np.asarray(array)).attrs["units"] = unit
        self.flush()

    def _maybe_flush(self):
        if time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    def flush(self):
        """Write all buffered rows and flush the HDF5 file to disk."""
        for path, blocks in self._pending.items():
            data = np.concatenate(blocks)
            ds = self._file[path]
            n = ds.shape[0]
            ds.resize(n + len(data), axis=0)
            ds[n:] = data
        self._pending.clear()
        self._flush_file()

    def close(self):
        if self._file.id.valid:
            self.flush()
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass(frozen=True)
class Table:
    """A series or event table: ``data`` rows, column names, one unit per column."""
    data: np.ndarray
    columns: list
    units: list

    def column(self, name):
        if self.data.dtype.names:
            return self.data[name]
        return self.data[:, self.columns.index(name)]


def _py(value):
    if isinstance(value, np.ndarray):
        return [_py(v) for v in value] if value.dtype.kind in "OSU" else value
    if isinstance(value, bytes):
        return value.decode()
    return value.item() if isinstance(value, np.generic) else value


class ResultsReader:
    """Read access to a results file (see module docstring for the layout)."""

    def __init__(self, path):
        self._file = h5py.File(path, "r")
        attrs = {k: _py(v) for k, v in self._file.attrs.items()}
        self.scene_config = attrs.pop("scene_config")
        self.metadata = attrs
        self._tables = {}
        self._snapshots = {}

        def visit(name, obj):
            kind = obj.attrs.get("kind")
            if kind in ("series", "events"):
                self._tables[name] = obj
            elif kind == "snapshot":
                self._snapshots[int(obj.attrs["step"])] = obj
        self._file.visititems(visit)

    def series(self):
        """Paths of the series tables, e.g. ['loads/cone/force']."""
        return sorted(p for p, ds in self._tables.items() if ds.attrs["kind"] == "series")

    def events(self):
        """Names of the event tables, e.g. ['breakage']."""
        return sorted(p.split("/", 1)[1] for p, ds in self._tables.items() if ds.attrs["kind"] == "events")

    def _table(self, path):
        ds = self._tables[path]
        columns = _py(ds.attrs["columns"])
        units = _py(ds.attrs["units"])
        return Table(ds[()], columns, [units] * len(columns) if isinstance(units, str) else units)

    def get_series(self, path):
        return self._table(path.strip("/"))

    def get_events(self, name):
        return self._table(f"events/{name}")

    def snapshots(self):
        """(step, time [s]) of every snapshot, by step."""
        return [(step, float(self._snapshots[step].attrs["time"])) for step in sorted(self._snapshots)]

    def get_snapshot(self, step):
        """name -> (array, unit) of the snapshot at ``step``."""
        group = self._snapshots[int(step)]
        return {name: (ds[()], _py(ds.attrs["units"])) for name, ds in group.items()}

    def close(self):
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_results(path):
    """Open a results file written by ``ResultsWriter`` for reading."""
    return ResultsReader(path)
