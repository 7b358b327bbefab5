"""NetCDF files of either flavour, read one variable at a time.

NetCDF 3 (classic `CDF\\x01`, 64-bit offset `CDF\\x02`) is read with scipy, memory-mapped, so
only the variables asked for are read. NetCDF 4 is HDF5 underneath (magic
`\\x89HDF\\r\\n\\x1a\\n`) and is read with h5py (the optional extra `netcdf4`), each variable a
dataset of the root group and each dimension a dimension scale (the netCDF-4 format). The
Seaglider basestation wrote NetCDF 3 for years and writes NetCDF 4 since basestation 3, with
~570 variables a dive of which a reader needs about fifteen; IOOS Glider DAC files are
NetCDF 4 or 3.

Values come out as the file stores them, then CF's `_FillValue`/`missing_value` become NaN and
`scale_factor`/`add_offset` are applied; characters (NetCDF `char`, e.g. QC flags) come out as
one string.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

NETCDF3_MAGICS = (b"CDF\x01", b"CDF\x02")
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
EXTRA = "pip install 'driftnav[netcdf4]' (h5py)"
# Variable names that say what a NetCDF 4 file is when h5py is missing: netCDF-4 stores them as
# HDF5 link names, plain bytes in the file.
_KINDS_BY_NAME = ((b"log_gps_time", "Seaglider basestation dive files"), (b"time_uv", "IOOS Glider DAC profiles"))


# Attributes HDF5 dimension scales and netCDF-4 keep for themselves (object references: slow to read).
_HDF5_BOOKKEEPING = frozenset({"DIMENSION_LIST", "REFERENCE_LIST", "CLASS", "NAME", "_Netcdf4Dimid",
                               "_Netcdf4Coordinates", "_nc3_strict"})


class NetCDF4Unreadable(ImportError):
    """A NetCDF 4 file, and h5py is not installed: the message says what the files seem to be and
    what to install."""


def magic(path) -> str | None:
    """'netcdf3', 'hdf5' or None from the first bytes of `path` (None also when unreadable)."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(HDF5_MAGIC))
    except OSError:
        return None
    if head[:4] in NETCDF3_MAGICS:
        return "netcdf3"
    return "hdf5" if head == HDF5_MAGIC else None


def _h5py():
    try:
        import h5py
    except ImportError:
        return None
    return h5py


def unreadable_netcdf4(where, files: list[Path]) -> NetCDF4Unreadable:
    """The error for NetCDF 4 `files` under `where` without h5py, naming what they hold (from
    the variable names in their bytes) and the extra to install."""
    kinds = set()
    for f in files:
        try:
            data = Path(f).read_bytes()
        except OSError:
            continue
        kinds |= {kind for name, kind in _KINDS_BY_NAME if name in data}
    what = " or ".join(sorted(kinds)) if kinds else "NetCDF 4 files of unknown kind"
    count = f"{len(files)} NetCDF 4 (HDF5) file{'s' if len(files) != 1 else ''}"
    return NetCDF4Unreadable(f"{where}: {count} ({what}); reading NetCDF 4 needs h5py, which is not "
                             f"installed: {EXTRA}")


def _text(raw):
    """An attribute as str (bytes decoded), arrays of one value as that value."""
    if isinstance(raw, (bytes, np.bytes_)):
        return raw.decode("utf-8", "replace")
    if isinstance(raw, np.ndarray) and raw.dtype.kind in "SU":
        return "".join(x.decode("utf-8", "replace") if isinstance(x, bytes) else str(x) for x in raw.reshape(-1))
    return raw


def _decode(data: np.ndarray, attrs: dict):
    """Numbers as float64 with fill values NaN and CF packing undone; characters as one string."""
    if data.dtype.kind in "SU":
        return b"".join(x if isinstance(x, bytes) else str(x).encode() for x in data.reshape(-1)).decode(
            "utf-8", "replace").strip("\x00 ")
    if data.dtype.kind not in "fiu":
        return None
    out = np.array(data, dtype=np.float64)
    for key in ("_FillValue", "missing_value"):
        fill = attrs.get(key)
        if fill is not None:
            values = np.asarray(fill, dtype=np.float64).reshape(-1)
            out[np.isin(out, values[np.isfinite(values)])] = np.nan
    if attrs.get("scale_factor") is not None:
        out *= float(np.asarray(attrs["scale_factor"]).reshape(-1)[0])
    if attrs.get("add_offset") is not None:
        out += float(np.asarray(attrs["add_offset"]).reshape(-1)[0])
    return out


class NetCDFFile:
    """One open NetCDF file: its variable names, and each variable's dimensions, attributes and
    values on demand."""

    def __init__(self, path: Path, kind: str, handle):
        self.path = path
        self.kind = kind
        self._h = handle
        # NetCDF 4: the root group's links; a dimension without a coordinate variable is one too
        # (an empty dataset without units), which no reader asks for.
        self.names = frozenset(handle.variables if kind == "netcdf3" else handle.keys())
        self._scale_names: dict = {}      # NetCDF 4: dimension scale -> its name (a slow lookup in HDF5)

    def dims(self, name: str) -> tuple[str, ...]:
        if self.kind == "netcdf3":
            return tuple(self._h.variables[name].dimensions)
        out = []
        for i, dim in enumerate(self._h[name].dims):
            if not len(dim):
                out.append(f"phony_dim_{i}")
                continue
            scale = dim[0]
            if scale.id not in self._scale_names:
                self._scale_names[scale.id] = scale.name.lstrip("/")
            out.append(self._scale_names[scale.id])
        return tuple(out)

    def attrs(self, name: str) -> dict:
        """The attributes of variable `name`, text decoded."""
        if self.kind == "netcdf3":
            return {k: _text(v) for k, v in self._h.variables[name]._attributes.items()}
        attrs = self._h[name].attrs
        return {k: _text(attrs[k]) for k in attrs.keys() if k not in _HDF5_BOOKKEEPING}

    def read(self, name: str):
        """Variable `name`: float64 (fill values NaN, CF packing undone), a string for characters,
        None for other types. KeyError when absent."""
        if name not in self.names:
            raise KeyError(name)
        if self.kind == "netcdf3":
            raw = np.array(self._h.variables[name].data)   # a copy: the mapping closes with the file
        else:
            raw = np.asarray(self._h[name][()])
        return _decode(raw, self.attrs(name))

    def global_attr(self, name: str):
        raw = self._h._attributes.get(name) if self.kind == "netcdf3" else self._h.attrs.get(name)
        value = _text(raw)
        if isinstance(value, np.ndarray):
            return value.reshape(-1)[0].item() if value.size else None
        return value.item() if isinstance(value, np.generic) else value


@contextmanager
def open_netcdf(path):
    """The NetCDF file `path` as a NetCDFFile (ValueError when it is not one, NetCDF4Unreadable
    for NetCDF 4 without h5py)."""
    path = Path(path)
    kind = magic(path)
    if kind == "netcdf3":
        from scipy.io import netcdf_file

        handle = netcdf_file(path, "r", mmap=True)
    elif kind == "hdf5":
        h5py = _h5py()
        if h5py is None:
            raise unreadable_netcdf4(path, [path])
        handle = h5py.File(path, "r")
    else:
        raise ValueError(f"{path}: not a NetCDF file")
    try:
        yield NetCDFFile(path, kind, handle)
    finally:
        handle.close()


def netcdf_files(path, test) -> list[Path]:
    """The files under `path` (a file, a folder, or a list of either) that pass `test`: a
    given file as it is, a folder's files by their content. A folder whose NetCDF 4 files
    cannot be looked into (no h5py) raises one NetCDF4Unreadable for them all."""
    if isinstance(path, (list, tuple)):
        return [f for p in path for f in netcdf_files(p, test)]
    p = Path(path)
    if not p.is_dir():
        return [p]
    out, unreadable = [], []
    for f in sorted(p.iterdir()):
        if not f.is_file():
            continue
        try:
            if test(f):
                out.append(f)
        except NetCDF4Unreadable:
            unreadable.append(f)
    if unreadable and not out:
        raise unreadable_netcdf4(p, unreadable)
    return out


def variable_names(path) -> frozenset[str] | None:
    """The variable names of a NetCDF file; None when it is not one or cannot be opened.

    NetCDF 4 without h5py: NetCDF4Unreadable.
    """
    if magic(path) is None:
        return None
    try:
        with open_netcdf(path) as nc:
            return nc.names
    except (OSError, ValueError, TypeError, KeyError):   # a damaged file; NetCDF4Unreadable passes
        return None
