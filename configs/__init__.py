"""The project's configuration: the TOML files and the one mechanism that validates them.

The TOML files ship as package data of this package, so an installed wheel has them too:
``flying_platform.toml`` (the vehicle, the controller and the daemon's tables),
``sitl.toml`` (the simulator's) and ``scenarios/*.toml`` (scenario files for ``--scenario``).

Modules, from pure to I/O:

- :mod:`configs.schema` — checkers declared in dataclass field metadata and
  :func:`~configs.schema.from_table`; no I/O, cheap to import (``mpc`` uses it);
- :mod:`configs.files` — reading TOML files and finding the shipped ones
  (``importlib.resources``);
- :mod:`configs.vehicle` — the ``[vehicle]`` and ``[controller]`` tables as
  :class:`mpc.models.flying_platform.FlyingPlatformParams` and :class:`mpc.ControllerConfig`,
  and the :class:`mpc.Controller` built from them.

This ``__init__`` imports nothing, so ``import configs.schema`` costs only that module.
"""
