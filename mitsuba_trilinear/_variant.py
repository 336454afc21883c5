"""Choose a Mitsuba JIT variant and check that its backend can actually run.

Mitsuba's LLVM kernels abort the process (``LLVM ERROR: Cannot select``) when
drjit picks up libLLVM 15 or 16, so we refuse such a setup with a message that
says what to install instead of letting the first render crash.

On an AVX-512 CPU the LLVM backend can also be narrowed to AVX2 (8 lanes instead
of 16), so that the kernels, the tests and the benchmarks run as they would on an
AVX2-only CPU: set ``MITSUBA_TRILINEAR_LLVM_ISA=avx2`` or call :func:`set_llvm_isa`;
or keep its AVX-512 code in packets of 8 (``avx512-8``), which renders faster where
512-bit operations run as two halves (AMD Zen 4).
"""

from __future__ import annotations

import ctypes
import os

import mitsuba as mi
import drjit as dr

#: Oldest libLLVM major version with which Mitsuba 3.9's LLVM kernels work.
MIN_LLVM_MAJOR = 17

_INSTALL_HINT = (
    "install a newer libLLVM (Debian/Ubuntu: 'apt-get install -y libllvm19') "
    "or point DRJIT_LIBLLVM_PATH at libLLVM.so version >= "
    f"{MIN_LLVM_MAJOR}"
)


#: Environment variable naming the instruction set LLVM kernels are built for.
ISA_ENV = "MITSUBA_TRILINEAR_LLVM_ISA"

#: Instruction sets :func:`set_llvm_isa` accepts besides ``"native"`` (what drjit chose
#: for this CPU): LLVM CPU, features and float32 lanes. ``x86-64-v3`` is the AVX2 level
#: (Haswell, Zen 1-3); its features are spelt out so that no AVX-512 instruction (not
#: even on 256-bit registers) is selected.
LLVM_ISAS = {
    "avx2": ("x86-64-v3", "+avx,+avx2,+fma,+f16c,+bmi,+bmi2,+lzcnt,+movbe,+popcnt,+sse4.2", 8),
    # The host's own CPU and features (None), in packets of 8: AVX-512 instructions on
    # 256-bit vectors. Where a CPU executes 512-bit operations as two halves (AMD Zen 4),
    # half as many lanes wait in each packet for its slowest ray, at the same work per lane.
    "avx512-8": (None, "+avx512f,+avx512vl", 8),
}


class VariantError(RuntimeError):
    """The active Mitsuba variant cannot run mitsuba-trilinear."""


def _jit_core():
    """drjit-core's target functions. drjit 1.5 does not bind them in Python, so they are
    reached through the shared library (C++ names, as the Itanium ABI spells them)."""
    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    try:
        get_cpu, get_features = lib._Z19jit_llvm_target_cpuv, lib._Z24jit_llvm_target_featuresv
        get_lanes, set_target = lib._Z21jit_llvm_vector_widthv, lib._Z19jit_llvm_set_targetPKcS0_j
    except AttributeError as exc:
        raise VariantError(f"this drjit ({dr.__version__}) does not export its LLVM target "
                           f"functions ({exc}); the instruction set cannot be chosen") from None
    get_cpu.restype = get_features.restype = ctypes.c_char_p
    get_lanes.restype = ctypes.c_uint32
    set_target.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    return get_cpu, get_features, get_lanes, set_target


def llvm_target() -> dict:
    """The LLVM backend's target: ``{"cpu": ..., "lanes": float32 lanes per packet,
    "isa": "AVX-512" | "AVX2" | ..., "host_isa": the same for what drjit chose for this
    CPU, "narrowed": whether :func:`set_llvm_isa` changed it}``."""
    get_cpu, get_features, get_lanes, _ = _jit_core()
    cpu, lanes = get_cpu().decode(), int(get_lanes())
    host_cpu, host_features, host_lanes = _host()
    return {"cpu": cpu, "lanes": lanes, "isa": _widest(get_features().decode()),
            "host_isa": _widest(host_features), "narrowed": (cpu, lanes) != (host_cpu, host_lanes)}


#: x86 vector extensions, widest first: ``/proc/cpuinfo`` flag, name, float32 lanes LLVM packs.
VECTOR_EXTENSIONS = (("avx512f", "AVX-512", 16), ("avx2", "AVX2", 8), ("avx", "AVX", 8), ("sse4_2", "SSE4.2", 4))


def widest_extension(flags: set) -> tuple[str, int] | None:
    """Name and lanes of the widest of :data:`VECTOR_EXTENSIONS` in ``flags`` (cpuinfo
    spelling), or None."""
    return next(((name, lanes) for flag, name, lanes in VECTOR_EXTENSIONS if flag in flags), None)


def _widest(features: str) -> str:
    """The widest extension an LLVM feature string (``+avx2,-avx512f,...``) enables."""
    enabled = {f[1:].replace(".", "_") for f in features.split(",") if f.startswith("+")}
    found = widest_extension(enabled)
    return found[0] if found else "unknown"


def set_llvm_isa(isa: str) -> int:
    """Build LLVM kernels from now on for ``isa`` (``"native"`` or one of :data:`LLVM_ISAS`)
    and return the float32 lanes per packet. Kernels already compiled stay as they are.

    Raises :class:`VariantError` for an unknown name, a non-LLVM variant, or a CPU
    without that instruction set (its kernels would stop on an illegal instruction).
    """
    if isa != "native" and isa not in LLVM_ISAS:
        raise VariantError(f"unknown LLVM instruction set {isa!r}; expected 'native' or one of: "
                           f"{', '.join(LLVM_ISAS)}")
    variant = mi.variant() or ""
    if not variant.startswith("llvm"):
        raise VariantError(f"an LLVM instruction set applies to LLVM variants only, "
                           f"not to {variant or 'no variant'!r}")
    *_, set_target = _jit_core()
    cpu, features, lanes = _host() if isa == "native" else LLVM_ISAS[isa]
    host = set(_host()[1].split(","))
    missing = [f[1:] for f in features.split(",") if f not in host]
    if missing:
        raise VariantError(f"this CPU lacks {', '.join(missing)}, which {isa!r} needs")
    if cpu is None:  # the host's CPU and features, another packet width
        cpu, features = _host()[:2]
    set_target(cpu.encode(), features.encode(), lanes)
    return lanes


_HOST: list = []


def _host() -> tuple:
    """CPU, features and lanes drjit chose for this CPU, read before any :func:`set_llvm_isa`."""
    if not _HOST:
        get_cpu, get_features, get_lanes, _ = _jit_core()
        cpu = get_cpu()
        if not cpu:
            raise VariantError("drjit's LLVM backend has not started (select an LLVM variant first)")
        _HOST.append((cpu.decode(), get_features().decode(), int(get_lanes())))
    return _HOST[0]


_ISA_APPLIED: list = []


def _isa_from_environment() -> None:
    """Apply :data:`ISA_ENV` once per process (unset or empty: the host's set)."""
    wanted = os.environ.get(ISA_ENV, "").strip().lower()
    if not wanted or _ISA_APPLIED:
        return
    try:
        set_llvm_isa(wanted)
    except VariantError as exc:
        raise VariantError(f"environment variable {ISA_ENV}={wanted!r}: {exc}") from None
    _ISA_APPLIED.append(wanted)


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
        _host()  # remembered before the environment narrows it
        _isa_from_environment()
    elif active.startswith("cuda") and not dr.has_backend(dr.JitBackend.CUDA):
        raise VariantError(f"Mitsuba variant {active!r} needs a CUDA device, and none is usable")
    return active
