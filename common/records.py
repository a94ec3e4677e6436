"""Quick constructors of frozen dataclasses for the hot paths.

A frozen dataclass's ``__init__`` sets each field through ``object.__setattr__``, slower than
filling the instance dict at once; a step builds and replaces many small
records (tracks, receive states, link counters). Both functions give the same object as the
dataclass's own ``__init__`` and ``dataclasses.replace`` for classes without ``__post_init__``,
slots or ``init=False`` fields (tests/test_kernels.py checks it), and raise TypeError on unknown
or missing field names as they do.
"""

from __future__ import annotations

from dataclasses import fields
from functools import lru_cache
from typing import Any, TypeVar

T = TypeVar("T")

_NEW = object.__new__


@lru_cache(maxsize=None)
def _field_names(cls: type) -> frozenset:
    return frozenset(f.name for f in fields(cls))


def evolve(obj: T, **changes: Any) -> T:
    """``dataclasses.replace(obj, **changes)``: the instance's dict copied and updated at once."""
    names = _field_names(type(obj))
    if not changes.keys() <= names:
        raise TypeError(f"{type(obj).__name__} has no field(s) {sorted(set(changes) - names)}")
    new = _NEW(type(obj))
    d = new.__dict__
    d.update(obj.__dict__)
    d.update(changes)
    return new


def build(cls: type[T], **values: Any) -> T:
    """``cls(**values)`` with every field given: the instance's dict filled at once."""
    if values.keys() != _field_names(cls):
        raise TypeError(f"{cls.__name__} needs exactly the fields {sorted(_field_names(cls))}")
    new = _NEW(cls)
    new.__dict__.update(values)
    return new
