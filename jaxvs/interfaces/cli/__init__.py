"""The ``jaxvs`` command line: simulate (``demo``, ``evaluate``), drive a robot (``serve``,
``keys``) and make the keypoint network (``render-keypoints``, ``train-keypoints``,
``eval-keypoints``). ``jaxvs COMMAND --help`` for each."""

from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from jaxvs.interfaces.cli import cache as _cache
from jaxvs.interfaces.cli import demo as _demo
from jaxvs.interfaces.cli import evaluate as _evaluate
from jaxvs.interfaces.cli.common import CommandError

__all__ = ["build_parser", "main", "CommandError"]

# Utilities that lived here, where they are now (public name, module): jaxvs.cli.<name> still
# gives them, with a DeprecationWarning.
_MOVED = {
    "demo_keypoints": ("jaxvs.demo_part", "jaxvs.sensing.demo_part"),
    "enable_compilation_cache": ("jaxvs.cache", "jaxvs.cache"),
    "add_part_arguments": ("jaxvs.interfaces.parts", "jaxvs.interfaces.parts"),
    "check_user_part_name": ("jaxvs.interfaces.parts", "jaxvs.interfaces.parts"),
    "part_flags": ("jaxvs.interfaces.parts", "jaxvs.interfaces.parts"),
    "part_from_args": ("jaxvs.interfaces.parts", "jaxvs.interfaces.parts"),
    "part_options": ("jaxvs.interfaces.parts", "jaxvs.interfaces.parts"),
}


def build_parser() -> argparse.ArgumentParser:
    """The parser of every ``jaxvs`` command: this package's (``demo``, ``evaluate``,
    ``cache``), the robot bridge's and the plugins' (:func:`_add_plugin_commands`)."""
    p = argparse.ArgumentParser(prog="jaxvs", description=__doc__.replace("``", ""))
    sub = p.add_subparsers(dest="command", required=True)
    _demo.add_command(sub)
    _evaluate.add_command(sub)
    _cache.add_command(sub)
    _add_plugin_commands(sub)
    return p


def _add_plugin_commands(sub) -> None:
    """Subcommands that live with their packages: ``serve``/``keys`` (:mod:`jaxvs.bridge_cli`)
    and those of every available plugin that adds commands (:func:`jaxvs.plugins.available`;
    ``keypoint_net``'s ``render-keypoints``, ``train-keypoints``, ``eval-keypoints``)."""
    from jaxvs import plugins
    from jaxvs.interfaces import bridge_cli

    bridge_cli.add_commands(sub)
    for plugin in plugins.available():
        if plugin.add_commands is not None:
            plugin.add_commands(sub)


def main(argv=None) -> int:
    """Run the command of ``argv`` (default ``sys.argv[1:]``); returns its exit status (2, with
    one ``error: ...`` line on stderr, for options a command refuses)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CommandError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def __getattr__(name: str):
    if name in _MOVED:
        public, module = _MOVED[name]
        warnings.warn(
            f"jaxvs.cli.{name} is now {public}.{name}; import it from there (the old name "
            "will be removed)",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(module), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":  # python -m jaxvs.cli runs this file
    sys.exit(main())
