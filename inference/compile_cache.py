"""Compile once per process: JAX's compilation cache in a private temporary folder.

``numpyro.infer.MCMC`` builds a new jitted sampling loop for every run, so a second ``fit`` of
the same model on other data of the same shapes would trace the loop again *and* hand the same
XLA program to the compiler again (about 10 s for the demo's ddCRP kernel).  The kernels keep
every problem array in their state -- nothing data-dependent is baked into the program -- so
the compiled executable can be reused: :func:`use_process_cache` points JAX's persistent
compilation cache at a folder of this process (created on first use, deleted at exit) and
every later compilation of an identical program is read back instead of compiled.

Nothing changes when the user has configured a cache folder of their own
(``jax_compilation_cache_dir``), and ``BEHAVIORZOO_COMPILE_CACHE=0`` turns this off.  Tracing
and lowering still run on every ``fit``; only XLA's compile step is skipped.
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import jax
from jax.experimental.compilation_cache import compilation_cache

_FOLDER: str | None = None


def use_process_cache() -> str | None:
    """Enable the per-process compilation cache (idempotent); return its folder, or None
    when the user's own cache is in use or ``BEHAVIORZOO_COMPILE_CACHE=0``."""
    global _FOLDER
    if _FOLDER is not None:
        return _FOLDER
    if os.environ.get("BEHAVIORZOO_COMPILE_CACHE", "1").strip() in ("0", "false", "no"):
        return None
    if jax.config.jax_compilation_cache_dir:
        return None
    folder = tempfile.mkdtemp(prefix="behaviorzoo-xla-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", folder)
    # Cache every program: a fit's programs are few and the second fit should find them all.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    # JAX decides once per process whether the cache is in use (at its first compilation,
    # which has usually happened by now): make it look again.
    compilation_cache.reset_cache()
    _FOLDER = folder
    return folder
