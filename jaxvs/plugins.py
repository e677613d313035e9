"""The registration point through which other packages plug into jaxvs (``keypoint_net`` does).

jaxvs imports no such package by name. A package declares a plugin in its metadata, the entry
point group ``jaxvs.plugins``::

    [project.entry-points."jaxvs.plugins"]
    keypoint_net = "keypoint_net.plugin:plugin"

and the object named is a :class:`Plugin` (or a function returning one). Where a package runs
from a source tree without being installed, ``JAXVS_PLUGINS`` (``module:attribute`` entries,
comma-separated) names plugins the same way.

What a plugin may provide, each optional:

- ``add_commands(subparsers)``: subcommands of ``jaxvs`` (``jaxvs train-keypoints``).
- ``image_detector(object_name, weights=None, mesh=None)``: a callable ``detect(image (H, W, 3)
  uint8) -> (z (N, 2), Q (N, 2, 2), mask (N,))``, what ``jaxvs serve`` runs on image frames.
- ``scene_detectors(parts, **options) -> (detectors, K)``: detector factories of rendered
  scenes for :func:`jaxvs.evaluation.evaluate` (``jaxvs evaluate --detector network``), with the
  controller intrinsics ``K`` (3, 3) they report in; ``close()`` frees what they hold.
- ``errors``: the exception types its factories raise for input they refuse (missing weights),
  which the command line reports as errors rather than crashes.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable
from importlib import metadata

__all__ = ["GROUP", "ENV", "Plugin", "available", "provider", "PluginUnavailable"]

GROUP = "jaxvs.plugins"
"""The entry point group plugins are declared in."""
ENV = "JAXVS_PLUGINS"
"""The environment variable naming plugins of packages that are not installed."""
CAPABILITIES = ("add_commands", "image_detector", "scene_detectors")


class PluginUnavailable(LookupError):
    """No plugin provides what was asked for; the message says what and how to get one."""


@dataclasses.dataclass(frozen=True)
class Plugin:
    """What one package adds to jaxvs (module docstring); every field but ``name`` optional."""

    name: str
    add_commands: Callable | None = None
    image_detector: Callable | None = None
    scene_detectors: Callable | None = None
    close: Callable[[], None] | None = None
    errors: tuple[type[BaseException], ...] = ()

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Plugin name must be a non-empty str, got {self.name!r}")
        for field in (*CAPABILITIES, "close"):
            value = getattr(self, field)
            if value is not None and not callable(value):
                raise ValueError(f"Plugin {self.name!r}: {field} must be callable or None")
        errors = tuple(self.errors)
        if not all(isinstance(e, type) and issubclass(e, BaseException) for e in errors):
            raise ValueError(f"Plugin {self.name!r}: errors must be exception types")
        object.__setattr__(self, "errors", errors)


def _resolve(obj, where: str) -> Plugin:
    plugin = obj() if callable(obj) and not isinstance(obj, Plugin) else obj
    if not isinstance(plugin, Plugin):
        raise TypeError(f"{where} is not a jaxvs.plugins.Plugin (got {type(plugin).__name__})")
    return plugin


def _from_env(value: str) -> list[Plugin]:
    out = []
    for entry in filter(None, (s.strip() for s in value.split(","))):
        module, sep, attr = entry.partition(":")
        if not sep or not module or not attr:
            raise ValueError(f"{ENV} entries are module:attribute, got {entry!r}")
        out.append(_resolve(getattr(importlib.import_module(module), attr), f"{ENV} {entry}"))
    return out


def available(environ=None) -> tuple[Plugin, ...]:
    """The plugins declared (entry points of :data:`GROUP`, then :data:`ENV` of ``environ``,
    default ``os.environ``), each once by name, in that order. An entry point whose package
    fails to import is skipped only when the missing module is that package itself."""
    environ = os.environ if environ is None else environ
    found: dict[str, Plugin] = {}
    for ep in metadata.entry_points(group=GROUP):
        try:
            plugin = _resolve(ep.load(), f"entry point {ep.name} ({ep.value})")
        except ModuleNotFoundError as err:
            if err.name != ep.value.split(":")[0].split(".")[0]:
                raise
            continue
        found.setdefault(plugin.name, plugin)
    for plugin in _from_env(environ.get(ENV, "")):
        found.setdefault(plugin.name, plugin)
    return tuple(found.values())


def provider(capability: str, environ=None) -> Plugin:
    """The first available plugin that provides ``capability`` (one of ``add_commands``,
    ``image_detector``, ``scene_detectors``).

    Raises:
      ValueError: an unknown ``capability``.
      PluginUnavailable: no plugin provides it (the message says how to install one).
    """
    if capability not in CAPABILITIES:
        raise ValueError(f"capability must be one of {CAPABILITIES}, got {capability!r}")
    for plugin in available(environ):
        if getattr(plugin, capability) is not None:
            return plugin
    raise PluginUnavailable(
        f"no jaxvs plugin provides {capability} (install keypoint_net, which this repository "
        f"ships: pip install -e ., or name one in {ENV})"
    )
