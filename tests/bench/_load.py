"""Import a ``bench/`` script as a module: the scripts run as ``python bench/<name>.py`` and are not
a package, so their tests load them by path.

Example:
    >>> load_bench("ablation").VARIANTS["no_fsgwp"]
    {'model.use_fsgwp': 'false'}
"""

import importlib.util
from pathlib import Path
from types import ModuleType

BENCH = Path(__file__).resolve().parents[2] / "bench"


def load_bench(name: str) -> ModuleType:
    """The module of ``bench/<name>.py``, executed fresh."""
    path = BENCH / f"{name}.py"
    if not path.is_file():
        raise FileNotFoundError(f"no bench script {path}")
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
