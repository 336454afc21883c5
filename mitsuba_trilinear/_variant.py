"""Choose a Mitsuba JIT variant and check that its backend can actually run.

Mitsuba's LLVM kernels abort the process (``LLVM ERROR: Cannot select``) when
drjit picks up libLLVM 15 or 16, so we refuse such a setup with a message that
says what to install instead of letting the first render crash.
"""

from __future__ import annotations

import mitsuba as mi
import drjit as dr

#: Oldest libLLVM major version with which Mitsuba 3.9's LLVM kernels work.
MIN_LLVM_MAJOR = 17

_INSTALL_HINT = (
    "install a newer libLLVM (Debian/Ubuntu: 'apt-get install -y libllvm19') "
    "or point DRJIT_LIBLLVM_PATH at libLLVM.so version >= "
    f"{MIN_LLVM_MAJOR}"
)


class VariantError(RuntimeError):
    """The active Mitsuba variant cannot run mitsuba-trilinear."""


def default_variant() -> str:
    """Return ``cuda_ad_rgb`` when a CUDA device is usable, else ``llvm_ad_rgb``."""
    if dr.has_backend(dr.JitBackend.CUDA) and "cuda_ad_rgb" in mi.variants():
        return "cuda_ad_rgb"
    return "llvm_ad_rgb"


def _set(variant: str) -> None:
    try:
        mi.set_variant(variant)
    except ImportError as exc:  # drjit cannot start the backend (e.g. no libLLVM)
        hint = _INSTALL_HINT if variant.startswith("llvm") else "check the CUDA driver"
        raise VariantError(f"cannot start Mitsuba variant {variant!r} ({exc}); {hint}") from None


def ensure_variant(variant: str | None = None) -> str:
    """Select ``variant`` (or keep the active one, or pick the default) and check it.

    Raises :class:`VariantError` for scalar variants, for a missing backend and
    for an LLVM library that is too old for Mitsuba's JIT.
    """
    if variant is not None:
        if variant not in mi.variants():
            raise VariantError(
                f"unknown Mitsuba variant {variant!r}; available: {', '.join(mi.variants())}"
            )
        if mi.variant() != variant:
            _set(variant)
    elif mi.variant() is None:
        _set(default_variant())

    active = mi.variant()
    if active.startswith("scalar"):
        raise VariantError(
            f"Mitsuba variant {active!r} is scalar; mitsuba-trilinear needs a JIT "
            "variant such as 'llvm_ad_rgb' or 'cuda_ad_rgb' (call "
            "mi.set_variant('llvm_ad_rgb') before importing mitsuba_trilinear)"
        )
    if active.startswith("llvm"):
        if not dr.has_backend(dr.JitBackend.LLVM):
            raise VariantError(
                f"Mitsuba variant {active!r} needs the LLVM backend, but drjit "
                f"found no usable libLLVM; {_INSTALL_HINT}"
            )
        major = dr.detail.llvm_version()[0]
        if major < MIN_LLVM_MAJOR:
            raise VariantError(
                f"drjit loaded libLLVM {major}, with which Mitsuba's LLVM kernels "
                f"crash; {_INSTALL_HINT}"
            )
    elif active.startswith("cuda") and not dr.has_backend(dr.JitBackend.CUDA):
        raise VariantError(f"Mitsuba variant {active!r} needs a CUDA device, and none is usable")
    return active
