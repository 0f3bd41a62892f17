"""SUMO's programs from the ``eclipse-sumo`` wheel, run with time limits and clear errors.

The wheels need no ``SUMO_HOME``: importing the ``sumo`` package sets it to the wheel's own
folder (which also turns on XML validation against the shipped schemas), and its ``bin/``
holds ``sumo`` and ``netconvert``. Every external run has a timeout and is killed on it, so a
bad input never leaves a process behind. SUMO 1.28 crashes (SIGSEGV) on some malformed
networks instead of reporting them; :func:`preflight` runs a candidate configuration in a
child process first, so that such a crash is a :class:`SumoError` here and never takes the
Python process (which hosts libsumo) down with it.
"""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Sequence
from pathlib import Path

__all__ = ["SumoError", "sumo_home", "binary", "run_tool", "preflight", "sumo_version"]

TOOL_TIMEOUT = 120.0  # s for one netconvert or preflight run


class SumoError(RuntimeError):
    """SUMO refused an input or failed while running; the message says which and why."""


def sumo_home() -> Path:
    """The SUMO installation of the ``eclipse-sumo`` wheel (sets ``SUMO_HOME`` if unset)."""
    try:
        import sumo
    except ImportError as err:  # pragma: no cover - a dependency of the package
        raise SumoError("the eclipse-sumo package is not installed: pip install "
                        "'eclipse-sumo==1.28.*' 'libsumo==1.28.*'") from err
    return Path(sumo.SUMO_HOME)


def sumo_version() -> str:
    """The installed eclipse-sumo version."""
    import importlib.metadata as md

    return md.version("eclipse-sumo")


def binary(name: str) -> str:
    """Path of a SUMO program (``sumo``, ``netconvert``), found through the ``sumo`` package."""
    home = sumo_home()
    path = home / "bin" / (name + (".exe" if os.name == "nt" else ""))
    if path.is_file():
        return str(path)
    import sumolib

    found = sumolib.checkBinary(name)
    if not os.path.isfile(found):
        raise SumoError(f"SUMO program {name!r} not found (looked in {home / 'bin'}); "
                        "reinstall eclipse-sumo")
    return found


def _explain(returncode: int) -> str:
    if returncode < 0:
        try:
            name = signal.Signals(-returncode).name
        except ValueError:
            name = f"signal {-returncode}"
        return f"crashed ({name})"
    return f"exited with status {returncode}"


def _messages(text: str, limit: int = 12) -> str:
    """SUMO's error and warning lines, the noise (progress, schema notes) left out."""
    keep = [ln.strip() for ln in text.splitlines()
            if ln.strip() and not ln.startswith(("Step #", "Loading", "Success"))]
    errors = [ln for ln in keep if "rror" in ln or ln.startswith(("In file", "At line"))]
    lines = errors or keep
    return "\n  ".join(lines[-limit:]) if lines else "(no message)"


def run_tool(name: str, args: Sequence[str], *, cwd: str | Path | None = None,
             timeout: float = TOOL_TIMEOUT, what: str = "") -> str:
    """Run SUMO program ``name`` with ``args``; return its output or raise a SumoError with
    SUMO's own messages (a run past ``timeout`` is killed)."""
    cmd = [binary(name), *map(str, args)]
    label = what or name
    try:
        done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout,
                              stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        raise SumoError(f"{label}: {name} ran longer than {timeout:.0f} s and was "
                        "stopped") from None
    if done.returncode != 0:
        raise SumoError(f"{label}: {name} {_explain(done.returncode)}:\n  "
                        f"{_messages(done.stderr + done.stdout)}")
    return done.stdout + done.stderr


def preflight(args: Sequence[str], *, what: str, timeout: float = TOOL_TIMEOUT) -> None:
    """Load a SUMO configuration (``args`` without the program) in a child ``sumo`` and run
    no step, so that errors and crashes on bad inputs happen there, not in libsumo."""
    run_tool("sumo", [*args, "--end", "0"], timeout=timeout,
             what=what)
