"""Loading a `benchmarks/` script as a module, for the tests of its numeric functions."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@contextmanager
def benchmark_script(name: str) -> Iterator[ModuleType]:
    """``benchmarks/NAME.py`` imported as the module ``NAME`` for the ``with`` block; the script's sibling
    imports (``_harness``, other scripts) resolve while it loads; the modules it added are dropped after."""
    before = set(sys.modules)
    sys.path.insert(0, str(BENCHMARKS))
    try:
        spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # dataclasses look their module up while the class is built
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(BENCHMARKS))
    try:
        yield module
    finally:
        for added in set(sys.modules) - before:
            if added in (name, "_harness") or (BENCHMARKS / f"{added}.py").is_file():
                sys.modules.pop(added, None)
