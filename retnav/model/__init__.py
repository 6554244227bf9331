"""Depth perception: the goal-conditioned ResNet-18, its training, export and predictors.

Light to import: the torch-based parts (``load_predictor``, ``RetNavModule``, ``build_net``,
``export_model``) are imported on first use, so navigation code that only needs the
:class:`Predictor` protocol or the :class:`OraclePredictor` does not pay for torch.
"""

from __future__ import annotations

import os
from importlib import import_module
from typing import TYPE_CHECKING, Any

from retnav.model.oracle import ErrorModel, OraclePredictor
from retnav.model.predictor import Predictor

if TYPE_CHECKING:  # pragma: no cover
    from retnav.model.predictor import NetworkPredictor

__all__ = [
    "ErrorModel",
    "OraclePredictor",
    "Predictor",
    "NetworkPredictor",
    "load_predictor",
    "export_model",
    "export_checkpoint",
    "RetNavModule",
    "ModelConfig",
    "TrainerConfig",
    "build_net",
]

_LAZY = {
    "NetworkPredictor": "retnav.model.predictor",
    "export_model": "retnav.model.export",
    "export_checkpoint": "retnav.model.export",
    "RetNavModule": "retnav.model.module",
    "ModelConfig": "retnav.model.config",
    "TrainerConfig": "retnav.model.config",
    "build_net": "retnav.model.net",
}


def load_predictor(path: str | os.PathLike, **kwargs: Any) -> NetworkPredictor:
    """Load an exported artifact as a :class:`Predictor`; see
    :func:`retnav.model.export.load_predictor` (raises ``DataError`` on a bad artifact)."""
    from retnav.model.export import load_predictor as _load

    return _load(path, **kwargs)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'retnav.model' has no attribute {name!r}")
