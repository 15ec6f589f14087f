"""The callgrind runs' precondition, shared by the benchmark scripts' tests."""

from __future__ import annotations

import shutil

import pytest
from _scripts import load


@pytest.fixture(scope="module")
def callgrind(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Skip without valgrind, a C compiler or ``<valgrind/callgrind.h>`` (the markers)."""
    if shutil.which("valgrind") is None:
        pytest.skip("valgrind is not installed")
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("no C compiler")
    instructions = load("instructions")
    try:
        instructions.build_marker(tmp_path_factory.mktemp("marker"))
    except instructions.MeasurementError as exc:
        pytest.skip(str(exc))
