"""A cheaper ``__init__`` for the pipeline's frozen result records.

A frozen dataclass's generated ``__init__`` sets each field through ``object.__setattr__``
(about 0.2 us a field here); a frame builds a dozen records with ~90 fields in all.
``quick_init`` gives such a class an ``__init__`` with the same signature and defaults that
stores into the instance's ``__dict__`` directly (a quarter of the time). The records stay
frozen dataclasses (fields, ``replace``, ``repr``, assignment refused) with the same values.
"""

from __future__ import annotations

import dataclasses


def quick_init(cls: type) -> type:
    """Replace ``cls``'s dataclass ``__init__`` (frozen, no ``__post_init__``, plain fields
    without factories) with one that stores the fields into the instance's ``__dict__``."""
    fields = dataclasses.fields(cls)
    params_ = getattr(cls, "__dataclass_params__", None)
    if params_ is None or not params_.frozen or hasattr(cls, "__post_init__") or hasattr(cls, "__slots__"):
        raise TypeError(f"{cls.__name__}: quick_init needs a plain frozen dataclass")
    params, defaults = [], {}
    for f in fields:
        plain = f.init and not f.kw_only and f.default_factory is dataclasses.MISSING
        if not plain or f.name in ("self", "_dict_") or f.name.startswith("_d_"):
            raise TypeError(f"{cls.__name__}.{f.name}: quick_init handles plain fields only")
        if f.default is dataclasses.MISSING:
            params.append(f.name)
        else:
            defaults[f"_d_{f.name}"] = f.default
            params.append(f"{f.name}=_d_{f.name}")
    body = "".join(f"    _dict_[{f.name!r}] = {f.name}\n" for f in fields)
    src = f"def __init__(self, {', '.join(params)}):\n    _dict_ = self.__dict__\n{body}"
    namespace: dict[str, object] = dict(defaults)
    exec(src, namespace)  # noqa: S102 - source built from the class's own field names
    init = namespace["__init__"]
    init.__qualname__ = f"{cls.__qualname__}.__init__"  # type: ignore[attr-defined]
    init.__doc__ = cls.__init__.__doc__  # type: ignore[misc]
    cls.__init__ = init  # type: ignore[misc]
    return cls
