"""What JIT kernels a piece of code launches (to check that an update recompiles nothing)."""

from __future__ import annotations

from typing import Callable

import drjit as dr


def kernel_hashes(fn: Callable[[], object]) -> set[str]:
    """Hashes of the JIT kernels that ``fn()`` launches."""
    dr.eval()
    dr.kernel_history()  # clears it
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        fn()
        dr.sync_thread()
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return {k["hash"] for k in history if k["type"] == dr.KernelType.JIT}
