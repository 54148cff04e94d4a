"""JAX's persistent compilation cache, shared by every process of a batch."""

from __future__ import annotations

import os

import jax

__all__ = ["enable_compilation_cache"]


def enable_compilation_cache(path=None) -> str:
    """Turn on JAX's persistent compilation cache (default ``~/.cache/jaxslam/jax``).

    ``JAXSLAM_CACHE_DIR`` overrides the default. Returns the folder.
    """
    folder = path or os.environ.get("JAXSLAM_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "jaxslam", "jax")
    os.makedirs(folder, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return folder
