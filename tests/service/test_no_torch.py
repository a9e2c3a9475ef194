"""The serving runtime must install and run without torch (the container image has none)."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import service


def test_no_service_module_imports_torch() -> None:
    modules = sorted(m.name for m in pkgutil.walk_packages(service.__path__, "service."))
    assert "service.range_image" in modules and "service.postprocess" in modules
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "loaded = sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.'))\n"
        "print(','.join(loaded))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"torch imported by the runtime: {result.stdout}"
