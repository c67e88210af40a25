"""The official OpenLane-V2 devkit (2.1.0), installed on demand, for equality tests."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import types

import pytest

DEVKIT_PACKAGES = ["openlanev2==2.1.0", "similaritymeasures", "opencv-python-headless", "iso3166"]


def load_devkit() -> tuple[types.ModuleType, types.ModuleType]:
    """`(evaluate module, distance module)` of `openlanev2.lanesegment.evaluation`, installing it when absent.

    The devkit installs with `pip install --no-deps` plus a few light packages; its imports reach
    `ortools.graph.pywrapgraph`, used only by the centerline F-score, which an empty module replaces.
    """
    if "ortools.graph.pywrapgraph" not in sys.modules:
        try:
            importlib.import_module("ortools.graph.pywrapgraph")
        except ImportError:
            ortools, graph, wrap = (
                types.ModuleType(n) for n in ("ortools", "ortools.graph", "ortools.graph.pywrapgraph")
            )
            ortools.graph, graph.pywrapgraph = graph, wrap
            sys.modules.update({"ortools": ortools, "ortools.graph": graph, "ortools.graph.pywrapgraph": wrap})
    try:
        importlib.import_module("openlanev2")
        importlib.import_module("similaritymeasures")
        importlib.import_module("cv2")
    except ImportError:
        cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", *DEVKIT_PACKAGES]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            message = f"could not install the OpenLane-V2 devkit: {done.stderr.strip().splitlines()[-1:]}"
            if os.environ.get("CI"):
                pytest.fail(message)
            pytest.skip(message)
        importlib.invalidate_caches()
    evaluate = importlib.import_module("openlanev2.lanesegment.evaluation.evaluate")
    distance = importlib.import_module("openlanev2.lanesegment.evaluation.distance")
    return evaluate, distance
