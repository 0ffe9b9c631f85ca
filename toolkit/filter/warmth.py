"""Whether the EKF's compiled kernels are in numba's on-disk cache yet, so a first run can say it compiles.

A fresh clone (or an edited kernel source) compiles the kernels once, which takes seconds; afterwards they
load from the cache (`__pycache__` beside the sources, or $NUMBA_CACHE_DIR) in milliseconds. The check
reads each kernel's small cache index, as numba itself would, and looks for an entry made by this machine
and this exact bytecode; it never compiles anything.
"""

from __future__ import annotations

from typing import Any

# the kernels a fuse run calls from Python, with what compiling each costs on a 2-core x86-64 machine
# (CPU s, benchmarks/bench_compile.py; callees compiled with them are included)
KERNEL_COMPILE_S: dict[str, float] = {
    "toolkit.filter.kernel.run_ops_flat": 15.0,
    "toolkit.filter.node._timer_schedule": 3.4,
    "toolkit.filter.kernel.columns_used": 0.2,
    "toolkit.filter.kernel._all_rows_equal": 0.1,
}


def _dispatchers() -> dict[str, Any]:
    from toolkit.filter import kernel, node

    modules = {"toolkit.filter.kernel": kernel, "toolkit.filter.node": node}
    return {name: getattr(modules[name.rsplit(".", 1)[0]], name.rsplit(".", 1)[1]) for name in KERNEL_COMPILE_S}


def is_cached(dispatcher: Any) -> bool:
    """Whether numba's cache holds a compiled version of `dispatcher` for this machine and its current source."""
    if dispatcher.overloads:  # compiled or loaded in this process already
        return True
    cache = getattr(dispatcher, "_cache", None)
    if cache is None or not hasattr(cache, "_cache_file"):
        return False
    try:
        tail = cache._index_key((), dispatcher.targetctx.codegen())[1:]  # machine and bytecode, any signature
        index = cache._cache_file._load_index()  # {} when missing or stale (source changed)
    except (OSError, AttributeError, TypeError, ValueError, EOFError):
        return False
    return any(key[1:] == tail for key in index)


def uncached_kernels() -> list[str]:
    """The kernels of a fuse run that a first call would compile (not in numba's cache)."""
    return [name for name, d in _dispatchers().items() if not is_cached(d)]


def compile_notice() -> str | None:
    """'compiling the filter kernels, once: ~N s' when some kernel is not cached yet, else None."""
    missing = uncached_kernels()
    if not missing:
        return None
    seconds = sum(KERNEL_COMPILE_S[name] for name in missing)
    return f"compiling the filter kernels, once: ~{max(1, round(seconds))} s"
