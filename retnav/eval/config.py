"""The configuration schema of ``retnav-evaluate`` (a leaf: no model or torch import)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from retnav import validate as check
from retnav.errors import ConfigError
from retnav.eval.metrics import DEFAULT_EDGES_MM, check_edges
from retnav.model.config import BACKENDS


@dataclass
class EvaluateApp:
    """Top-level config of ``retnav-evaluate`` (``configs/evaluate.yaml``).

    Attributes:
        artifact: the exported model directory.
        cache_dir: the cache to evaluate on; null = the training cache recorded in the
            artifact. A cache whose manifest digest differs from the artifact's
            ``cache_manifest_hash`` is *foreign*: all of it is one ``test`` split.
        output_dir: where the report goes; null = ``<artifact>/../eval``.
        groups_mm: distance-group edges (mm); the last group is open (to infinity).
        max_samples: most samples predicted per split (a random subset; seed ``seed``).
        last_mm: "within the last N mm" metrics use |d| < last_mm.
        slant_within_mm: ``slant.csv`` (Z error by approach slant) uses |d| < this.
        write_sidecar: write ``val_error_table`` and ``sigma2_table`` (the variances the
            navigation's geometry fit reads) into the artifact's sidecar. null (default) =
            true on the training cache, false on a foreign cache or with the int8 backend, so
            figures from another cache or graph never replace the training's validation
            variances unless asked.
        backend: ``auto``, ``torchscript``, ``onnx`` or ``onnx_int8`` (see ``load_predictor``).
        seed: subset seed.
        progress: show a progress bar.
    """

    artifact: str = "data/runs/train/artifact"
    cache_dir: str | None = None
    output_dir: str | None = None
    groups_mm: list[float] = field(default_factory=lambda: list(DEFAULT_EDGES_MM[:-1]))
    max_samples: int = 3000
    last_mm: float = 2.0
    slant_within_mm: float = 1.0
    write_sidecar: bool | None = None
    backend: str = "auto"
    seed: int = 0
    progress: bool = True

    def validate(self) -> EvaluateApp:
        """Check every field; raises :class:`ConfigError`."""
        if not self.artifact:
            raise ConfigError("artifact", self.artifact, "the exported model's directory")
        check_edges([*self.groups_mm, math.inf], "groups_mm")
        check.integer("max_samples", self.max_samples, lo=1)
        check.positive("last_mm", self.last_mm, " mm")
        check.positive("slant_within_mm", self.slant_within_mm, " mm")
        if self.write_sidecar is not None:
            check.boolean("write_sidecar", self.write_sidecar)
        check.choice("backend", self.backend, BACKENDS)
        check.integer("seed", self.seed, lo=0)
        check.boolean("progress", self.progress)
        return self
