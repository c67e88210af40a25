"""exelmap: explainable, element-based HD-map change detection and update (after ExelMap, Wild et al. 2024)."""

import importlib
import importlib.util
import sys
import types
from typing import Any

__version__ = "0.1.0"


class _Deferred(types.ModuleType):
    """Stands in for a module until an attribute of it is used, then imports it and takes its place.

    av2's geometry and map modules import `matplotlib.pyplot` at module level for debugging plots that exelmap never
    draws with them, and importing pyplot is a third of `exelmap prepare`'s start-up. With this stand-in in
    `sys.modules`, `import matplotlib.pyplot as plt` binds it at no cost; `plt.anything` (exelmap's own pictures,
    or a user's code) imports the real module once and forwards to it. (The standard library's `LazyLoader` loads
    on the import statement itself in Python 3.11, which checks the module's `__spec__`.)
    """

    def __getattr__(self, attr: str) -> Any:  # only for attributes the stand-in does not have
        real = sys.modules.get(self.__name__)
        if real is self or real is None:
            del sys.modules[self.__name__]
            real = importlib.import_module(self.__name__)
        return getattr(real, attr)


if "matplotlib.pyplot" not in sys.modules and importlib.util.find_spec("matplotlib") is not None:
    sys.modules["matplotlib.pyplot"] = _Deferred("matplotlib.pyplot")
