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

Every compiled program also stays loaded: JAX's in-memory caches keep it, and its machine code
lives in memory mappings of the process (about 600 per ``fit`` of a subgoal model).  Linux
caps a process's mappings (``vm.max_map_count``, usually 65 530), and a long loop of fits --
a full experiment, or a few hundred fits in a notebook -- ends in XLA's "LLVM compilation
error: Cannot allocate memory" and a crash.  :func:`release_compiled_code` empties JAX's caches
once the process holds more than half its allowance; ``fit`` and every experiment's result
store call it, and the compilation cache above turns the next compilation into a read.
"""

from __future__ import annotations

import atexit
import gc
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


#: Release compiled code once the process holds this fraction of its memory-mapping allowance.
MAPPING_FRACTION = 0.5
_DEFAULT_MAP_LIMIT = 65530


def mapping_count() -> int | None:
    """The process's memory mappings (lines of ``/proc/self/maps``), None where unknown."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def mapping_limit() -> int:
    """The kernel's cap on one process's mappings (``vm.max_map_count``)."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return _DEFAULT_MAP_LIMIT


def release_compiled_code(fraction: float = MAPPING_FRACTION, *, log=None) -> bool:
    """Empty JAX's in-memory caches (``jax.clear_caches``) when the process holds more than
    ``fraction`` of its mapping allowance; return whether it did.

    Compiled programs that nothing else references are unloaded with them, and their
    mappings freed; a later call of a jitted function traces it again (and, with the process
    cache on, reads its compiled program back).  Costs one read of ``/proc/self/maps``
    (about a millisecond per 10 000 mappings) when nothing needs releasing.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction: expected a number in (0, 1], got {fraction!r}")
    count = mapping_count()
    if count is None or count <= fraction * mapping_limit():
        return False
    jax.clear_caches()
    gc.collect()
    if log is not None:
        log(f"released compiled code: {count} memory mappings -> {mapping_count()}")
    return True
