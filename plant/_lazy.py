"""The lazy public API of a package (PEP 562), one implementation for every package.

``plant``, ``tuner`` and :mod:`tuner.analysis.certificate` map each public name to the
module that defines it; the name is imported the first time it is used, so importing the
package is cheap (``import tuner`` loads neither CasADi nor cvxpy).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_api(
    package: str, api: dict[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for the package ``package``.

    Parameters
    ----------
    package : str
        The package's name, for the error message.
    api : dict
        Public name -> ``"module"`` or ``"module:attribute"`` (the attribute's name in its
        module, when it differs from the public name).
    namespace : dict
        The package's ``globals()``: a name is kept there once imported.
    """

    def __getattr__(name: str) -> Any:
        """Import ``name`` from its module on first use and keep it."""
        where = api.get(name)
        if where is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module, _, attribute = where.partition(":")
        value = getattr(importlib.import_module(module), attribute or name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        """The package's own names and its public API."""
        return sorted({*namespace, *api})

    return __getattr__, __dir__
