"""Running a test's script in a fresh interpreter with a time bound (tests/test_concurrency.py,
tests/test_resources.py): a crash (drjit aborts the process) or a deadlock fails the test with
the child's stacks instead of taking the whole test run down or hanging it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a child process that imports the package from this checkout."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


def run_isolated(*parts: str, timeout: float, env: dict[str, str] | None = None) -> str:
    """Run the script of ``parts`` (each dedented on its own) in ``python -c``; return its stdout.

    A crash prints the stacks of every thread (``faulthandler``), and so does a child
    still running ``timeout - 5`` seconds in, which then exits; one still there at
    ``timeout`` is killed. Any of these, or a non-zero exit, fails with what the child
    printed. ``env``: more environment variables.
    """
    watchdog = ("import faulthandler; faulthandler.enable(); "
                f"faulthandler.dump_traceback_later({max(timeout - 5, 1)}, exit=True)\n")
    code = watchdog + "\n".join(textwrap.dedent(part) for part in parts)
    try:
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=child_env(**(env or {})), cwd=ROOT, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        stderr = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else exc.stderr or ""
        raise AssertionError(f"no result within {timeout} s (deadlock?):\n{stderr[-6000:]}") from None
    if run.returncode != 0:
        hung = "Timeout (" in run.stderr
        raise AssertionError(("hung (deadlock?), stacks:\n" if hung else f"exit status {run.returncode}:\n")
                             + run.stderr[-6000:])
    return run.stdout
