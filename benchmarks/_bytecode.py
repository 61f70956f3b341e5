"""Byte-compile the hdrsff sources before whole processes are timed.

An installed package carries its bytecode (``pip install`` compiles every module at install time),
and an editable checkout normally writes it at the first import.  Where ``PYTHONDONTWRITEBYTECODE``
is set (as on this project's machines) nothing is written, so every ``hdrsff`` process would compile
all of its modules from source again: about 0.15-0.2 s of each run.  The benchmarks time hdrsff as it
runs once installed, so they compile it first (``compileall`` writes the ``__pycache__`` files
explicitly; Python still checks each one against its source's time stamp and size).
"""
from __future__ import annotations

import compileall
from pathlib import Path

SRC = Path(__file__).resolve().parent.parent / "src" / "hdrsff"


def bytecompile() -> None:
    """Write the bytecode of every module of ``src/hdrsff`` that lacks an up-to-date one."""
    compileall.compile_dir(str(SRC), quiet=1)
