"""The ``difftetris`` command line (spaCy's shape): ``app`` and the shared option helpers
live in ``app``, each command in its own module, imported here explicitly so that every
command is registered on ``app`` before ``main`` runs."""

from . import (  # noqa: F401  (registers commands)
    bench,
    compare,
    data,
    eval,
    improve,
    report,
    train,
    train_dqn,
    train_value,
)
from .app import app, main

__all__ = ["app", "main"]
