"""A cheaper ``__init__`` for the frozen dataclasses built every control tick. Pure: no dependencies.

A frozen dataclass's generated ``__init__`` sets each field with ``object.__setattr__`` (the class's own
``__setattr__`` refuses), about 0.1-0.15 us a field; a tick builds ~70 fields' worth of them (its state,
references, solve result, command, phase and tick output, the telemetry values). :func:`frozen_init`
replaces that ``__init__`` with one of the same signature and defaults that sets the instance dict in one
step, as :func:`vtol_companion.control.types.replaced` does for copies. The instances are the same: fields,
equality, hashing, repr, pickling and immutability are the dataclass's own.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

T = TypeVar("T")

_MISSING = object()


def frozen_init(cls: type[T]) -> type[T]:
    """Class decorator, under ``@dataclass(frozen=True)``: the one-step ``__init__`` (see the module doc).

    Only for the plain case it is exact in: every field in ``__init__``, positional-or-keyword, no
    ``__post_init__``, no ``__slots__``, no ``InitVar``."""
    if not dataclasses.is_dataclass(cls) or not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise TypeError(f"frozen_init: {cls.__name__} is not a frozen dataclass")
    if hasattr(cls, "__post_init__") or "__slots__" in cls.__dict__:
        raise TypeError(f"frozen_init: {cls.__name__} has __post_init__ or __slots__")
    fields = dataclasses.fields(cls)
    if any(not f.init or f.kw_only for f in fields):
        raise TypeError(f"frozen_init: {cls.__name__} has init=False or keyword-only fields")
    namespace: dict[str, Any] = {"_new_dict": object.__setattr__, "_MISSING": _MISSING}
    params, factories = [], []
    for f in fields:
        if f.default is not dataclasses.MISSING:
            namespace[f"_default_{f.name}"] = f.default
            params.append(f"{f.name}=_default_{f.name}")
        elif f.default_factory is not dataclasses.MISSING:
            namespace[f"_factory_{f.name}"] = f.default_factory
            params.append(f"{f.name}=_MISSING")
            factories.append(f"    if {f.name} is _MISSING:\n        {f.name} = _factory_{f.name}()\n")
        else:
            params.append(f.name)
    body = ", ".join(f"{f.name!r}: {f.name}" for f in fields)
    source = (
        f"def __init__(self, {', '.join(params)}):\n{''.join(factories)}"
        f"    _new_dict(self, '__dict__', {{{body}}})\n"
    )
    exec(source, namespace)
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"
    init.__module__ = cls.__module__
    init.__doc__ = cls.__init__.__doc__
    cls.__init__ = init  # type: ignore[misc]
    return cls
