"""Edit a saved .npz file, for tests of how readers treat broken files."""

from __future__ import annotations

import numpy as np


def rewrite_npz(src, dst, **changes):
    """Copy ``src`` to ``dst`` with arrays replaced (``name=array``) or deleted (``name=None``)."""
    with np.load(src, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    np.savez(dst, **arrays)
    return dst
