"""SOFA (AES69) export of a secondary-path model, convention GeneralFIR-E 2.0.

Data.IR has dimensions (M, R, N, E): one measurement, the error mics as
receivers, the taps, and the secondary sources as emitters. Written with the
netCDF4 package (the optional extra ``sofa``), which SOFA readers open.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from . import __version__
from .errors import BpcError

__all__ = ["write_sofa"]


def write_sofa(path, g: np.ndarray, *, fs: float, mics: np.ndarray, sources: np.ndarray,
               title: str = "", comment: str = "") -> None:
    """Write G_hat (M_mics, J, I) as a GeneralFIR-E SOFA file, atomically."""
    try:
        import netCDF4
    except ImportError:
        raise BpcError("SOFA export needs the netCDF4 package: pip install 'bpc-rt[sofa]'") \
            from None
    path = Path(path)
    R, E, N = g.shape
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        ds = netCDF4.Dataset(tmp, "w", format="NETCDF4")
        now = time.strftime("%Y-%m-%d %H:%M:%S")
        for k, v in {"Conventions": "SOFA", "Version": "2.1",
                     "SOFAConventions": "GeneralFIR-E", "SOFAConventionsVersion": "2.0",
                     "APIName": "bpc-rt", "APIVersion": __version__,
                     "ApplicationName": "bpc-rt", "ApplicationVersion": __version__,
                     "AuthorContact": "", "Organization": "", "License":
                     "No license provided, ask the author for permission",
                     "DataType": "FIR-E", "RoomType": "free field", "Title": title,
                     "DateCreated": now, "DateModified": now, "Comment": comment,
                     "History": "", "References": "", "Origin": ""}.items():
            ds.setncattr(k, v)
        for name, size in (("I", 1), ("C", 3), ("M", 1), ("R", R), ("E", E), ("N", N),
                           ("S", 0)):
            ds.createDimension(name, size if size else None)

        def var(name, dims, data, **attrs):
            v = ds.createVariable(name, "f8", dims)
            v[:] = data
            for a, val in attrs.items():
                v.setncattr(a, val)

        var("ListenerPosition", ("I", "C"), np.zeros((1, 3)), Type="cartesian", Units="metre")
        var("ListenerUp", ("I", "C"), np.array([[0.0, 0.0, 1.0]]))
        var("ListenerView", ("I", "C"), np.array([[1.0, 0.0, 0.0]]), Type="cartesian",
            Units="metre")
        var("ReceiverPosition", ("R", "C", "I"), np.asarray(mics, float)[:, :, None],
            Type="cartesian", Units="metre")
        var("SourcePosition", ("I", "C"), np.zeros((1, 3)), Type="cartesian", Units="metre")
        var("SourceUp", ("I", "C"), np.array([[0.0, 0.0, 1.0]]))
        var("SourceView", ("I", "C"), np.array([[1.0, 0.0, 0.0]]), Type="cartesian",
            Units="metre")
        var("EmitterPosition", ("E", "C", "I"), np.asarray(sources, float)[:, :, None],
            Type="cartesian", Units="metre")
        var("Data.IR", ("M", "R", "N", "E"), np.transpose(g, (0, 2, 1))[None])
        var("Data.SamplingRate", ("I",), np.array([float(fs)]), Units="hertz")
        # the responses hold their delays (latency and flight time): no extra delay
        var("Data.Delay", ("M", "R", "E"), np.zeros((1, R, E)))
        ds.close()
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
