"""Which NetCDF a file is (from its magic bytes) and what variables it holds, for either flavour.

NetCDF 3 (classic `CDF\\x01`, 64-bit offset `CDF\\x02`) is read with scipy; NetCDF 4 is HDF5
underneath (magic `\\x89HDF\\r\\n\\x1a\\n`) and needs h5netcdf, the optional extra `ioos`. The
Seaglider basestation wrote NetCDF 3 for years and writes NetCDF 4 since basestation 3; IOOS
Glider DAC files are NetCDF 4.
"""

from __future__ import annotations

import numpy as np

NETCDF3_MAGICS = (b"CDF\x01", b"CDF\x02")
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
EXTRA_HINT = "reading NetCDF 4 glider files needs the optional extra: pip install 'driftnav[ioos]' (h5netcdf)"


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


def h5netcdf():
    try:
        import h5netcdf as module
    except ImportError as exc:
        raise ImportError(EXTRA_HINT) from exc
    return module


def variable_names(path) -> set[str] | None:
    """The variable names of a NetCDF file; None when it is not one or cannot be opened.

    For an HDF5 file without the `ioos` extra the names cannot be read: ImportError.
    """
    kind = magic(path)
    try:
        if kind == "netcdf3":
            from scipy.io import netcdf_file

            with netcdf_file(path, "r", mmap=False) as nc:
                return set(nc.variables)
        if kind == "hdf5":
            with h5netcdf().File(path, "r") as nc:
                return set(nc.variables)
    except (OSError, ValueError, TypeError, KeyError):
        return None
    return None


def _value(data: np.ndarray):
    """Numbers as a float64 array, characters (NetCDF `char`, e.g. QC flags) as one string."""
    if data.dtype.kind in "fiu":
        return np.array(data, dtype=np.float64)
    if data.dtype.kind in "SU":
        return b"".join(x if isinstance(x, bytes) else str(x).encode() for x in data.reshape(-1)).decode(
            "utf-8", "replace").strip("\x00 ")
    return None


def read_all(path, variable_attrs: tuple[str, ...], global_attrs: tuple[str, ...]):
    """Every variable (numbers as float64, characters as a string, else None) with its
    dimensions and the named attributes, and the named global attributes:
    ({name: (data, dims, attrs)}, globals)."""
    out: dict = {}
    if magic(path) == "netcdf3":
        from scipy.io import netcdf_file

        with netcdf_file(path, "r", mmap=False) as nc:
            for name, v in nc.variables.items():
                out[name] = (_value(v.data), tuple(v.dimensions),
                             {a: getattr(v, a) for a in variable_attrs if hasattr(v, a)})
            return out, {a: getattr(nc, a) for a in global_attrs if hasattr(nc, a)}
    with h5netcdf().File(path, "r") as nc:
        for name, v in nc.variables.items():
            out[name] = (_value(np.asarray(v[...])), tuple(v.dimensions),
                         {a: v.attrs[a] for a in variable_attrs if a in v.attrs})
        return out, {a: nc.attrs[a] for a in global_attrs if a in nc.attrs}
