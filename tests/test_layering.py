"""Import direction between the top-level folders: runtime/ (the CLI) imports bench/, so bench/
must not import runtime/, not even through another module (a circle makes import order matter)."""

import subprocess
import sys

CHECK = """
import importlib, pkgutil, sys
import zenpref.bench as bench
for module in pkgutil.iter_modules(bench.__path__):
    importlib.import_module("zenpref.bench." + module.name)
print(" ".join(sorted(name for name in sys.modules if name.startswith("zenpref.runtime"))))
"""


def test_bench_imports_nothing_of_runtime():
    # A fresh interpreter: this test process may have imported runtime/ already.
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"bench/ pulls in {out.stdout.strip()}"
