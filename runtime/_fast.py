"""Lazy access to the compiled controller kernels (:mod:`runtime._kernels`)."""

from __future__ import annotations

import threading

import numpy as np

_LOCK = threading.Lock()
_K = None
_C = None


def kernels():
    """The compiled kernels module (numba is a dependency of the project)."""
    global _K
    if _K is None:
        with _LOCK:
            if _K is None:
                from . import _kernels

                _K = _kernels
    return _K


def crowd_kernels():
    """The compiled crowd kernels module (:mod:`runtime._crowd_kernels`)."""
    global _C
    if _C is None:
        with _LOCK:
            if _C is None:
                from . import _crowd_kernels

                _C = _crowd_kernels
    return _C


def closure(parents, joints) -> np.ndarray:
    """Sorted indices of ``joints`` and all their ancestors (int64)."""
    keep = np.zeros(len(parents), bool)
    for j in np.atleast_1d(joints):
        j = int(j)
        while j >= 0 and not keep[j]:
            keep[j] = True
            j = int(parents[j])
    return np.flatnonzero(keep).astype(np.int64)


def run_single_threaded(fn, n_items, *args):
    """Call a parallel kernel on one thread for small batches (see motions.kinematics)."""
    from motions.kinematics import PARALLEL_MIN_CHARACTERS

    numba = kernels().numba
    prev = numba.get_num_threads()
    want = 1 if n_items < PARALLEL_MIN_CHARACTERS else prev
    if want == prev:
        return fn(*args)
    numba.set_num_threads(want)
    try:
        return fn(*args)
    finally:
        numba.set_num_threads(prev)
