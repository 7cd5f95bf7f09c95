"""Restricted unpickling of the official SMPL / SMPL+H / SMPL-X ``.pkl`` model files.

Those files are Python-2 pickles of a dict holding numpy arrays, ``scipy.sparse`` matrices and
``chumpy`` objects. A plain ``pickle.load`` would run whatever callable the file names, so this
unpickler resolves only the globals those files need and refuses every other one. Neither scipy
nor chumpy is imported: their classes are replaced by placeholders that merely record the pickled
state, and after loading every placeholder is converted to a plain numpy array.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

# numpy's own reconstruction helpers, taken from what numpy itself pickles so the lookup works
# whether this numpy calls the module ``numpy.core`` (1.x) or ``numpy._core`` (2.x).
_NUMPY_RECONSTRUCT = np.ndarray((0,)).__reduce__()[0]
_NUMPY_SCALAR = np.float64(0).__reduce__()[0]

# A pickled sparse matrix can state any shape; refuse to densify one larger than this.
MAX_DENSE_SPARSE_ELEMENTS = 50_000_000


class UnsafePickleError(ValueError):
    """The pickle names a global outside the allowlist (it could run arbitrary code)."""


class PickleContentError(ValueError):
    """An allowed object in the pickle holds state that cannot be turned into arrays."""


class _PickledObject:
    """Stands in for a class that must not be imported; records what the pickle hands it."""

    pickled_global = "?"

    def __new__(cls, *args, **kwargs):
        obj = super().__new__(cls)
        obj.args, obj.state = args, None
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state

    def state_dict(self, source: str) -> dict:
        # BUILD may hand over (dict, slot_state); neither chumpy nor scipy use slots.
        state = self.state[0] if isinstance(self.state, tuple) and len(self.state) == 2 else self.state
        if not isinstance(state, dict):
            raise PickleContentError(f"{source}: {self.pickled_global} object has no dict state")
        return state


class _SparseMatrix(_PickledObject):
    """A pickled ``scipy.sparse`` csc/csr matrix."""

    compressed_axis = 1  # csc compresses columns; csr overrides with 0 (rows)


class _ChumpyObject(_PickledObject):
    """A pickled ``chumpy`` node; its value is in the state dict (``x`` for a plain ``Ch``)."""


_placeholder_classes: dict[tuple[str, str], type] = {}


def _placeholder(base: type, module: str, name: str, **attrs) -> type:
    key = (module, name)
    if key not in _placeholder_classes:
        _placeholder_classes[key] = type(name, (base,), {"pickled_global": f"{module}.{name}", **attrs})
    return _placeholder_classes[key]


def _reconstruct_placeholder(cls, base, state):
    """``copyreg._reconstructor`` limited to placeholders built on ``object`` (protocol 0/1 pickles)."""
    if not (isinstance(cls, type) and issubclass(cls, _PickledObject)) or base is not object:
        raise UnsafePickleError(f"copyreg._reconstructor called with {cls!r}, {base!r}")
    return cls.__new__(cls)


def _allowed_globals() -> dict[tuple[str, str], object]:
    allowed: dict[tuple[str, str], object] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for numpy_core in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(numpy_core, "_reconstruct")] = _NUMPY_RECONSTRUCT
        allowed[(numpy_core, "scalar")] = _NUMPY_SCALAR
    for builtins_module in ("builtins", "__builtin__"):  # Python 3 / Python 2 spelling
        allowed[(builtins_module, "object")] = object
        allowed[(builtins_module, "set")] = set  # chumpy pickles its ``_dirty_vars`` set
    for copyreg_module in ("copyreg", "copy_reg"):
        allowed[(copyreg_module, "_reconstructor")] = _reconstruct_placeholder
    for fmt, compressed_axis in (("csc", 1), ("csr", 0)):
        for module in (f"scipy.sparse.{fmt}", f"scipy.sparse._{fmt}"):  # old / new scipy layout
            name = f"{fmt}_matrix"
            allowed[(module, name)] = _placeholder(_SparseMatrix, module, name, compressed_axis=compressed_axis)
    return allowed


_ALLOWED_GLOBALS = _allowed_globals()


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler for Python-2 SMPL-family pickles that resolves only allowlisted globals."""

    def __init__(self, file, source: str = "<pickle>"):
        super().__init__(file, encoding="latin1")  # Python 2 ``str`` holds raw array bytes
        self.source = source

    def find_class(self, module: str, name: str):
        allowed = _ALLOWED_GLOBALS.get((module, name))
        if allowed is not None:
            return allowed
        if module == "chumpy" or module.startswith("chumpy."):
            return _placeholder(_ChumpyObject, module, name)
        raise UnsafePickleError(
            f"{self.source}: refusing to load global '{module}.{name}' "
            "(not part of an SMPL-family model file; it could run code)"
        )


def load_pickle(path: str | Path) -> object:
    """Load an SMPL-family pickle; the result holds only plain Python and numpy values."""
    source = str(path)
    with open(path, "rb") as file:
        raw = RestrictedUnpickler(file, source).load()
    return to_plain(raw, source)


def to_plain(obj: object, source: str = "<pickle>", _memo: dict | None = None) -> object:
    """Replace every placeholder inside ``obj`` (dicts, lists, tuples) by a numpy array."""
    memo = {} if _memo is None else _memo
    if id(obj) in memo:
        return memo[id(obj)]
    if isinstance(obj, _SparseMatrix):
        result = _sparse_to_dense(obj, source, memo)
    elif isinstance(obj, _ChumpyObject):
        result = _chumpy_value(obj, source, memo)
    elif isinstance(obj, dict):
        result = memo[id(obj)] = {}  # registered first: the pickle may hold cycles
        result.update((key, to_plain(value, source, memo)) for key, value in obj.items())
    elif isinstance(obj, list):
        result = memo[id(obj)] = []
        result.extend(to_plain(item, source, memo) for item in obj)
    elif isinstance(obj, tuple):
        result = tuple(to_plain(item, source, memo) for item in obj)
    else:
        return obj
    memo[id(obj)] = result
    return result


def _sparse_to_dense(matrix: _SparseMatrix, source: str, memo: dict) -> np.ndarray:
    state = matrix.state_dict(source)
    shape = state.get("_shape", state.get("shape"))  # newer scipy stores ``_shape``
    try:
        rows, cols = (int(n) for n in shape)
        data = np.asarray(to_plain(state["data"], source, memo)).reshape(-1)
        indices = np.asarray(to_plain(state["indices"], source, memo), dtype=np.int64).reshape(-1)
        indptr = np.asarray(to_plain(state["indptr"], source, memo), dtype=np.int64).reshape(-1)
    except (KeyError, TypeError, ValueError) as exc:
        raise PickleContentError(f"{source}: malformed {matrix.pickled_global} state ({exc!r})") from exc
    if rows < 0 or cols < 0 or rows * cols > MAX_DENSE_SPARSE_ELEMENTS:
        raise PickleContentError(f"{source}: {matrix.pickled_global} of shape {(rows, cols)} is too large")
    num_major, num_minor = (cols, rows) if matrix.compressed_axis == 1 else (rows, cols)
    nnz = int(indptr[-1]) if indptr.size else 0
    if (
        indptr.size != num_major + 1 or indptr[0] != 0 or np.any(np.diff(indptr) < 0)
        or nnz > min(data.size, indices.size)
        or (nnz and (indices[:nnz].min() < 0 or indices[:nnz].max() >= num_minor))
    ):
        raise PickleContentError(f"{source}: inconsistent {matrix.pickled_global} index arrays")
    major = np.repeat(np.arange(num_major), np.diff(indptr))
    minor = indices[:nnz]
    dense = np.zeros((rows, cols), dtype=data.dtype)
    # np.add.at, not assignment: a non-canonical matrix may repeat an entry, meaning the sum.
    np.add.at(dense, (minor, major) if matrix.compressed_axis == 1 else (major, minor), data[:nnz])
    return dense


def _chumpy_value(node: _ChumpyObject, source: str, memo: dict) -> object:
    """The value a chumpy node would compute, for the node kinds model files contain.

    A plain ``chumpy.ch.Ch`` stores its value as ``x``; ``chumpy.reordering.Select`` picks
    ``a.ravel()[idxs]``. Other chumpy ops would need chumpy's maths: they come back as their
    state dict, tagged with ``chumpy_class``, so a caller can say which field is unusable.
    """
    state = node.state_dict(source)
    if node.pickled_global == "chumpy.ch.Ch" and "x" in state:
        return np.asarray(to_plain(state["x"], source, memo))
    if node.pickled_global == "chumpy.reordering.Select" and "a" in state and "idxs" in state:
        selected_from = to_plain(state["a"], source, memo)
        if isinstance(selected_from, np.ndarray):
            picked = selected_from.ravel()[np.asarray(to_plain(state["idxs"], source, memo))]
            shape = state.get("preferred_shape")
            return picked.reshape(shape) if shape is not None else picked
    plain_state = {key: to_plain(value, source, memo) for key, value in state.items()}
    return {"chumpy_class": node.pickled_global, **plain_state}
