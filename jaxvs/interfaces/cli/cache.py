"""``jaxvs cache``: show or clear the cache of compiled programs and keypoint renders
(:mod:`jaxvs.cache`)."""

from __future__ import annotations

from jaxvs.interfaces.cli.common import CommandError

__all__ = ["add_command", "cmd_cache"]

_WHAT = {"xla": "compiled programs", "keypoints": "keypoint renders and training runs"}


def add_command(sub) -> None:
    """Register ``jaxvs cache`` on an argparse subparsers object."""
    c = sub.add_parser(
        "cache",
        help="show or clear the cache of compiled programs and keypoint renders",
        description="The cache's folder ($JAXVS_CACHE_DIR, default ~/.cache/jaxvs) and what "
        "each part holds; --clear deletes it (everything in it is rebuilt on demand).",
    )
    c.add_argument(
        "--clear", nargs="*", default=None, metavar="KIND",
        help="delete these parts (xla, keypoints; none named: both)",
    )  # fmt: skip
    c.set_defaults(func=cmd_cache)


def cmd_cache(args) -> int:
    from jaxvs import cache

    if args.clear is not None:
        try:
            gone = cache.clear(args.clear or cache.KINDS)
        except ValueError as err:
            raise CommandError(f"--clear: {err}") from None
        for folder in gone:
            print(f"deleted {folder}")
        if not gone:
            print("nothing to delete")
        return 0
    print(f"{cache.root()} (${cache.ENV})")
    for kind, size in cache.usage().items():
        print(f"  {kind + '/':<11} {size / 2**20:9.1f} MiB  {_WHAT[kind]}")
    return 0
