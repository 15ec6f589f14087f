"""Which kernels run: the compiled :mod:`mpc._kernels`, or the pure-Python ones.

``pip install`` builds ``mpc._kernels`` from ``mpc/_kernels.c`` where a C compiler is present
(setup.py, ``optional=True``); without it, or with ``IHMPC_KERNELS=python`` in the environment,
every kernel runs in numpy. Both compute the same maths (tests/mpc/test_kernels.py checks
they agree); docs/performance.md has what each costs. ``IHMPC_KERNELS=native`` makes a missing
extension an import error instead of a fallback.
"""

from __future__ import annotations

import importlib.metadata
import os
from collections.abc import Callable
from types import ModuleType
from typing import Any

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


#: DAQP releases whose C structs (DAQPProblem, DAQPSettings, DAQPResult) mpc/_kernels.c
#: declares: only these are called directly; any other goes through ``daqp.solve``.
DAQP_DIRECT_VERSIONS = frozenset({"0.11.0"})

_daqp_direct: dict[int, Callable[..., Any] | None] = {}


def daqp_direct(kernels: ModuleType | None, daqp: ModuleType) -> Callable[..., Any] | None:
    """``kernels.daqp_solve`` bound to the loaded ``daqp`` extension's C entry, or None: no
    compiled kernels, a DAQP release whose structs are not known here, or an extension that
    does not export ``daqp_quadprog`` (then ``daqp.solve`` is called, the same solver)."""
    if kernels is None:
        return None
    key = id(kernels)
    if key not in _daqp_direct:
        _daqp_direct[key] = _bind(kernels, daqp)
    return _daqp_direct[key]


def _bind(kernels: ModuleType, daqp: ModuleType) -> Callable[..., Any] | None:
    try:
        version = importlib.metadata.version("daqp")
    except importlib.metadata.PackageNotFoundError:
        return None
    path = getattr(daqp, "__file__", None)
    if version not in DAQP_DIRECT_VERSIONS or not path or not hasattr(kernels, "daqp_bind"):
        return None
    try:
        bound = kernels.daqp_bind(path)
    except ImportError:
        return None
    return kernels.daqp_solve if bound else None
