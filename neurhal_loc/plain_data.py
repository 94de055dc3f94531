"""Reading .npy files that users hand in without running code from them.

np.load(allow_pickle=True) unpickles object arrays, and a pickle can run anything while it is read.
LoFTR's dump (a pickled list of dicts of arrays) needs an object array, so its pickle is read by an
unpickler that builds only plain data: dicts, lists, tuples, strings, numbers (pickle's own opcodes)
and numpy arrays, dtypes and scalars. Anything else is refused before it is built."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

# What a pickled numpy array needs (numpy 1 and 2 name the module differently).
_NUMPY_CLASSES = {
    (module, name)
    for module in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
} | {("numpy", "ndarray"), ("numpy", "dtype")}


class _PlainDataUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _NUMPY_CLASSES:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to build {module}.{name}: only plain data and numpy arrays are read")


def load_npy_plain(path: str | Path) -> np.ndarray:
    """The array in a .npy file; an object array's pickle is read as plain data only (UnpicklingError else)."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        _, _, dtype = read_header(f)
        if not dtype.hasobject:
            f.seek(0)
            return np.load(f, allow_pickle=False)
        array = _PlainDataUnpickler(f).load()
    if not isinstance(array, np.ndarray):
        raise pickle.UnpicklingError("the file's pickle is not an array")
    return array
