"""The package's lazily resolved exports, as a fresh interpreter sees them."""

import subprocess
import sys

CHECK = """
import types, pytest_policysafety as p
names = sorted(p.__all__)  # Certificate before certify: its module is imported first
for n in names:
    getattr(p, n)
bad = [n for n in names if isinstance(getattr(p, n), types.ModuleType)]
assert not bad, f"exports that resolve to modules: {bad}"
from pytest_policysafety import certify
assert callable(certify)
"""


def test_every_export_resolves_to_its_object_whatever_the_order():
    """Importing the submodule ``certify`` used to rebind the package's ``certify`` to the module."""
    done = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
