"""What the ``jaxvs`` commands share: refusing an option with one line that names its flag."""

from __future__ import annotations

__all__ = ["CommandError", "flagged", "names"]


class CommandError(Exception):
    """A command refuses its options: :func:`jaxvs.cli.main` prints ``error: <message>`` and
    returns exit status 2."""


def flagged(err: Exception, flags: dict[str, str]) -> CommandError:
    """``err``, whose message starts with the name of the argument it refuses (the library's
    messages do, :mod:`jaxvs._checks`), as a :class:`CommandError` naming the command-line flag
    ``flags`` maps that name to (argument -> flag); a name not in ``flags`` stays as it is."""
    msg = str(err)
    name = msg.split(" ", 1)[0]
    return CommandError(flags.get(name, name) + msg[len(name) :])


def names(text: str) -> list[str]:
    """The names of a comma-separated list, stripped, empty ones left out (``"a, b,"`` ->
    ``["a", "b"]``); the library checks what they name."""
    return [n.strip() for n in text.split(",") if n.strip()]
