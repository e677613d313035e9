"""The public module names: ``jaxvs.so3`` is :mod:`jaxvs.lie.so3`, the same module object.

:mod:`jaxvs` lists the names (:data:`jaxvs.MODULES`); this module makes ``import jaxvs.so3``,
``from jaxvs.so3 import exp`` and ``from jaxvs import so3`` resolve to the module in its layer,
loaded on first use.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds ``jaxvs.<name>`` for a name in ``modules`` and loads it as the module it names."""

    def __init__(self, modules: dict[str, str]):
        self.modules = dict(modules)

    def find_spec(self, fullname, path=None, target=None):
        pkg, _, name = fullname.rpartition(".")
        if pkg != "jaxvs" or self.modules.get(name, fullname) == fullname:
            return None
        import importlib.util

        target = self.modules[name]
        origin = importlib.util.find_spec(target).origin  # python -m jaxvs.cli: sys.argv[0]
        return importlib.machinery.ModuleSpec(fullname, self, origin=origin)

    def create_module(self, spec):
        return importlib.import_module(self.modules[spec.name.rpartition(".")[2]])

    def exec_module(self, module):  # the module is loaded already
        pass

    def get_code(self, fullname):
        """The code of the module the alias names (``python -m jaxvs.cli`` runs it)."""
        import importlib.util

        name = fullname.rpartition(".")[2]
        target = self.modules[name]
        return importlib.util.find_spec(target).loader.get_code(target)


def install(modules: dict[str, str]) -> None:
    """Resolve ``jaxvs.<name>`` to ``modules[name]``."""
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        # First: an alias is no file, and no other finder may answer for its name.
        sys.meta_path.insert(0, _Alias(modules))


def attribute(name: str, modules: dict[str, str]):
    """``jaxvs.<name>`` as an attribute (``import jaxvs; jaxvs.servo``): the module, imported."""
    if name in modules:
        return importlib.import_module(f"jaxvs.{name}")
    raise AttributeError(f"module 'jaxvs' has no attribute {name!r}")
