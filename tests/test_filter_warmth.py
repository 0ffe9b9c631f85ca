"""The compile notice: numba's cache state of the EKF kernels, read without compiling anything."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from toolkit.filter import warmth


def _in_fresh_process(code: str, numba_dir: Path) -> str:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(numba_dir)}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300, check=True)
    return r.stdout.strip()


def test_an_empty_cache_is_reported_and_a_compiled_kernel_is_not(tmp_path):
    nb = tmp_path / "numba"
    show = "from toolkit.filter import warmth as w; print(w.uncached_kernels()); print(w.compile_notice())"
    missing, notice = _in_fresh_process(show, nb).splitlines()
    assert missing == str(list(warmth.KERNEL_COMPILE_S))
    total = round(sum(warmth.KERNEL_COMPILE_S.values()))
    assert notice == f"compiling the filter kernels, once: ~{total} s"
    assert not nb.exists() or not any(nb.rglob("*.nbc"))  # the check compiled nothing
    # compile one (cheap) kernel into that cache: a fresh process then finds it, and only it
    _in_fresh_process(
        "import numpy as np; from toolkit.filter import kernel as K; K.columns_used(np.zeros((2, 15), bool))", nb
    )
    missing, notice = _in_fresh_process(show, nb).splitlines()
    assert missing == str([k for k in warmth.KERNEL_COMPILE_S if not k.endswith(".columns_used")])
    assert notice.startswith("compiling the filter kernels, once: ~")


def test_a_kernel_used_in_this_process_counts_as_cached():
    import numpy as np

    from toolkit.filter import kernel as K

    K.columns_used(np.zeros((1, 15), bool))
    assert warmth.is_cached(K.columns_used)
