"""The ``difftetris`` command line (spaCy's shape): ``app`` and the shared option helpers
live in ``app``, each command in its own module, imported here explicitly so that every
command is registered on ``app`` before ``main`` runs."""

from . import bench, compare, data, eval, report, train, train_dqn  # noqa: F401  (registers commands)
from .app import app, main

__all__ = ["app", "main"]
