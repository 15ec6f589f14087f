"""Which kernels run: the compiled :mod:`mpc._kernels`, or the pure-Python ones.

``pip install`` builds ``mpc._kernels`` from ``mpc/_kernels.c`` where a C compiler is present
(setup.py, ``optional=True``); without it, or with ``IHMPC_KERNELS=python`` in the environment,
every kernel runs in numpy. Both compute the same maths (tests/mpc/test_kernels.py checks
they agree); docs/performance.md has what each costs. ``IHMPC_KERNELS=native`` makes a missing
extension an import error instead of a fallback.
"""

from __future__ import annotations

import os
from types import ModuleType

ENVIRONMENT = "IHMPC_KERNELS"
"""``auto`` (default), ``native`` or ``python``."""


def _import() -> tuple[ModuleType | None, str]:
    try:
        from . import _kernels  # type: ignore[attr-defined]
    except ImportError as exc:
        return None, str(exc)
    return _kernels, ""


compiled, _missing = _import()
"""The compiled module whatever the environment says (None: not built)."""


def _choose() -> tuple[ModuleType | None, str]:
    choice = os.environ.get(ENVIRONMENT, "auto").strip().lower() or "auto"
    if choice not in ("auto", "native", "python"):
        raise ImportError(f"{ENVIRONMENT}={choice!r}: expected auto, native or python")
    if choice == "python":
        return None, f"pure Python ({ENVIRONMENT}=python)"
    if compiled is None:
        if choice == "native":
            raise ImportError(
                f"{ENVIRONMENT}=native but mpc._kernels is not built ({_missing}); reinstall "
                "with a C compiler present (pip install -e .), or unset it"
            )
        return None, f"pure Python (mpc._kernels not built: {_missing})"
    return compiled, "compiled (mpc._kernels)"


native, description = _choose()
"""The process's kernels (None: pure Python) and a one-line description for logs."""


def select(use_native: bool | None) -> ModuleType | None:
    """The kernels for one object: ``None`` follows the process's choice, ``True`` requires the
    compiled module, ``False`` takes the pure-Python kernels.

    Raises
    ------
    ImportError
        ``True`` but the compiled module was not built.
    """
    if use_native is None:
        return native
    if not use_native:
        return None
    if compiled is None:
        raise ImportError(f"compiled kernels requested but mpc._kernels is not built: {_missing}")
    return compiled
