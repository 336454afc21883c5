"""Import-time variant checks: clear errors instead of crashes inside LLVM."""

from __future__ import annotations

import ast
import glob
import os
import subprocess
import sys

import pytest


def _import_in_subprocess(prelude: str = "", env: dict | None = None) -> subprocess.CompletedProcess:
    code = f"{prelude}\nimport mitsuba_trilinear as mt\nimport mitsuba as mi\nprint('variant', mi.variant())"
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, **(env or {})}, timeout=120
    )


def _llvm_refused(env: dict) -> subprocess.CompletedProcess:
    """Import with ``env``; the import must fail (skipped where a GPU makes LLVM unneeded)."""
    out = _import_in_subprocess(env=env)
    if "cuda_ad_rgb" in out.stdout:
        pytest.skip("a CUDA device is present, so the LLVM backend is not needed")
    assert out.returncode != 0
    return out


def test_default_variant_is_jit():
    out = _import_in_subprocess()
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] in ("llvm_ad_rgb", "cuda_ad_rgb")


def test_scalar_variant_refused():
    out = _import_in_subprocess("import mitsuba as mi; mi.set_variant('scalar_rgb')")
    assert out.returncode != 0
    assert "VariantError: Mitsuba variant 'scalar_rgb' is scalar" in out.stderr
    assert "llvm_ad_rgb" in out.stderr


def test_missing_llvm_refused():
    out = _llvm_refused({"DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM.so"})
    assert "VariantError" in out.stderr and "apt-get install -y libllvm19" in out.stderr


@pytest.mark.skipif(not glob.glob("/usr/lib/*/libLLVM-15.so*"), reason="needs the system's libLLVM 15")
def test_old_llvm_refused_without_crash():
    old = sorted(glob.glob("/usr/lib/*/libLLVM-15.so*"))[0]
    out = _llvm_refused({"DRJIT_LIBLLVM_PATH": old})
    assert out.returncode == 1, out.stderr  # a Python exception, not an abort inside LLVM
    assert "libLLVM 15" in out.stderr and "libllvm19" in out.stderr


def test_an_unknown_instruction_set_is_refused_by_name():
    out = _llvm_refused({"MITSUBA_TRILINEAR_LLVM_ISA": "avx9"})
    assert "MITSUBA_TRILINEAR_LLVM_ISA='avx9'" in out.stderr and "one of: avx2" in out.stderr


@pytest.mark.parametrize("isa, name, needs", [("avx2", "AVX2", ("AVX2", "AVX-512")), ("avx512-8", "AVX-512", ("AVX-512",))])
def test_the_llvm_kernels_can_be_narrowed_and_back(isa, name, needs):
    """``avx2``: AVX2 code in packets of 8; ``avx512-8``: the host's AVX-512 code in packets
    of 8. A CPU without the instruction set refuses it by name, before any kernel runs."""
    from mitsuba_trilinear._variant import llvm_target

    code = ("from mitsuba_trilinear._variant import llvm_target, set_llvm_isa\n"
            "print('narrowed', llvm_target())\n"
            "set_llvm_isa('native'); print('native', llvm_target())")
    run = subprocess.run([sys.executable, "-c", "import mitsuba as mi; mi.set_variant('llvm_ad_rgb')\n" + code],
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MITSUBA_TRILINEAR_LLVM_ISA": isa})
    if llvm_target()["host_isa"] not in needs:
        assert run.returncode != 0 and f"MITSUBA_TRILINEAR_LLVM_ISA={isa!r}" in run.stderr
        assert "this CPU lacks" in run.stderr
        return
    assert run.returncode == 0, run.stderr
    narrowed, native = (ast.literal_eval(line.split(" ", 1)[1]) for line in run.stdout.splitlines())
    assert (narrowed["isa"], narrowed["lanes"], narrowed["narrowed"]) == (name, 8, True)
    assert native["narrowed"] is False and native["isa"] == narrowed["host_isa"]
    assert native["lanes"] == (16 if native["isa"] == "AVX-512" else 8)


def test_set_llvm_isa_refuses_an_unknown_name():
    from mitsuba_trilinear._variant import VariantError, set_llvm_isa

    with pytest.raises(VariantError, match="unknown LLVM instruction set 'sse9'"):
        set_llvm_isa("sse9")
