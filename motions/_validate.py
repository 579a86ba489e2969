"""Small checks shared by the data-model constructors: each raises a ValueError
subclass whose message names the field, the expected shape and what was found."""

from __future__ import annotations

import numpy as np


def frozen(a: np.ndarray) -> np.ndarray:
    """A read-only, C-contiguous copy of ``a``."""
    a = np.array(a, copy=True, order="C")
    a.flags.writeable = False
    return a


def as_array(error: type[ValueError], field: str, value, dtype, shape: tuple) -> np.ndarray:
    """``value`` as an array of ``dtype`` whose shape matches ``shape``.

    ``shape`` holds ints for fixed sizes and None for free ones. Raises ``error``
    naming ``field`` on a wrong shape, a non-numeric value or a non-finite entry.
    """
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise error(f"{field}: not an array ({exc})") from None
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise error(f"{field}: expected numbers, got dtype {a.dtype}")
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + \
        ("," if len(shape) == 1 else "") + ")"
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        raise error(f"{field}: expected shape {want}, got {a.shape}")
    if np.issubdtype(a.dtype, np.floating) or np.issubdtype(dtype, np.floating):
        bad = ~np.isfinite(a.astype(np.float64, copy=False))
        if np.any(bad):
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise error(f"{field}: non-finite value {float(a[idx])} at index {idx} "
                        f"({int(bad.sum())} in all)")
    if np.issubdtype(dtype, np.integer) and not np.issubdtype(a.dtype, np.integer):
        if a.size and np.any(a != np.round(a)):
            idx = tuple(int(i) for i in np.argwhere(a != np.round(a))[0])
            raise error(f"{field}: expected integers, got {a[idx]!r} at index {idx}")
    return a.astype(dtype, copy=False)


def unit_quaternions(error: type[ValueError], field: str, q: np.ndarray,
                     tol: float = 1e-3) -> np.ndarray:
    """Quaternions ``(..., 4)`` renormalised; raises when one is far from unit length."""
    n = np.linalg.norm(q, axis=-1)
    bad = np.abs(n - 1.0) > tol
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise error(f"{field}: quaternion at index {idx} has norm {float(n[idx]):.6g}, "
                    f"expected 1 (x, y, z, w order)")
    # Rescale only what is off unit length, so stored unit quaternions read back unchanged.
    scale = np.where(np.abs(n - 1.0) > 1e-12, n, 1.0)
    return q / scale[..., None]
