"""Full float32 matrix products on every backend for the numeric modules' public functions
(:func:`jaxvs.xla_options.full_precision`, which says why)."""

from __future__ import annotations

import inspect

from jaxvs.xla_options import full_precision


def wrap_public(namespace: dict) -> None:
    """Wrap the plain functions a module lists in ``__all__`` with :func:`full_precision`
    (called once at the end of the module, so its own calls go through the wrapped ones)."""
    for name in namespace.get("__all__", ()):
        fn = namespace.get(name)
        if inspect.isfunction(fn) and not hasattr(fn, "__wrapped_precision__"):
            w = full_precision(fn)
            w.__wrapped_precision__ = True
            namespace[name] = w
