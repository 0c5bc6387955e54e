"""The core packages (scenes, teachers, fields, grasping, data) import no Drake."""

from __future__ import annotations

import json
import subprocess
import sys

CORE_PACKAGES = ("f3rm_drake.scenes", "f3rm_drake.teachers", "f3rm_drake.fields", "f3rm_drake.grasping",
                 "f3rm_drake.data")

#: Run in a fresh interpreter: imports the packages, then every module in them, and names the first
#: import after which a ``pydrake`` module is loaded.
PROBE = """
import importlib, json, pkgutil, sys
packages = json.loads(sys.argv[1])

def drake():
    return sorted(m for m in sys.modules if m == "pydrake" or m.startswith("pydrake."))

def probe():
    for name in packages:
        importlib.import_module(name)
        if drake():
            return name
    for name in packages:
        for info in pkgutil.walk_packages(sys.modules[name].__path__, name + "."):
            importlib.import_module(info.name)
            if drake():
                return info.name
    return None

culprit = probe()
print(json.dumps({"culprit": culprit, "drake": drake()[:5]}))
"""


def test_core_packages_and_all_their_modules_import_no_drake():
    run = subprocess.run([sys.executable, "-c", PROBE, json.dumps(CORE_PACKAGES)], capture_output=True,
                         text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["culprit"] is None, f"importing {result['culprit']} loads Drake ({', '.join(result['drake'])})"
