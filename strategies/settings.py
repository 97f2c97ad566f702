"""The typed config sections of the built-in strategies (``adapt.replay``, ``adapt.urma``).

Each belongs to one :class:`~scenecl.strategies.spec.StrategySpec` (its ``settings``). They live
here, apart from the strategies' code, so that loading a config does not import Avalanche.
"""

from __future__ import annotations

from pydantic import Field, field_validator

from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.section import Section


class ReplayConfig(Section):
    memory_size: int | None = Field(None, ge=1, description="N_M; None = memory_fraction of pool")
    memory_fraction: float = Field(0.1, gt=0.0, le=1.0)
    ratio: tuple[int, int] = (4, 1)
    scene_memory_size: int = Field(0, ge=0, description="sequential: pseudo-labelled slots")

    @field_validator("ratio")
    @classmethod
    def _positive_ratio(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 1:
            raise ValueError(f"ratio new:memory {v[0]}:{v[1]} needs two positive numbers "
                             "(for no replay, use the finetune strategy)")
        return v

    def memory_batch_size(self, batch_size: int) -> int:
        """Replayed samples per batch of ``batch_size`` new ones; exact, or a ConfigError."""
        new, mem = self.ratio
        if (batch_size * mem) % new:
            raise ConfigError(
                f"adapt.replay.ratio {new}:{mem} with adapt.batch_size {batch_size} gives no "
                f"whole number of replayed samples per batch; choose batch_size a multiple of {new}"
            )
        return batch_size * mem // new


class UrmaConfig(Section):
    """The URMA baseline (strategies/urma.py): K auxiliary decoders on Dropout2d features, loss
    CE(confident self pseudo-labels) + lambda_ent·entropy + lambda_unc·Σ MSE(aux, main); SGD at
    ``lr`` (auxiliary decoders × ``aux_lr_mult``) with poly decay; best and last of ``epochs``."""

    epochs: int = Field(10, ge=1)
    aux_decoders: int = Field(4, ge=1)
    dropout: float = Field(0.5, ge=0.0, lt=1.0)
    lambda_ent: float = Field(1.0, ge=0.0)
    lambda_unc: float = Field(0.1, ge=0.0)
    aux_lr_mult: float = Field(10.0, gt=0.0)
    confident_top: float = Field(0.2, gt=0.0, le=1.0, description="kept fraction per class")
    lr: float = Field(1e-3, gt=0.0)
    poly_power: float = Field(0.9, ge=0.0, description="lr = lr·(1 − step/steps)^power")
