"""The probabilistic sensor model of OctoMap, in one options struct (OctoMap's defaults)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


def logodds(p: float) -> np.float32:
    """log(p / (1 - p)) rounded to float32, as OctoMap stores it."""
    return np.float32(math.log(p / (1.0 - p)))


def probability(log_odds: float) -> float:
    return 1.0 - 1.0 / (1.0 + math.exp(float(log_odds)))


class SensorModel(BaseModel):
    """Hit/miss probabilities, clamping and the occupancy threshold, as in ``octomap::OcTree``."""

    model_config = ConfigDict(frozen=True)

    prob_hit: float = Field(0.7, gt=0.5, lt=1.0, description="P(occupied | endpoint in cell)")
    prob_miss: float = Field(0.4, gt=0.0, lt=0.5, description="P(occupied | ray passed cell)")
    clamp_min: float = Field(0.1192, gt=0.0, lt=1.0, description="lower clamping probability")
    clamp_max: float = Field(0.971, gt=0.0, lt=1.0, description="upper clamping probability")
    occupancy_threshold: float = Field(0.5, gt=0.0, lt=1.0, description="occupied when >=")

    @model_validator(mode="after")
    def _ordered(self) -> SensorModel:
        if not self.clamp_min < self.occupancy_threshold < self.clamp_max:
            raise ValueError(
                "need clamp_min < occupancy_threshold < clamp_max, got "
                f"{self.clamp_min} / {self.occupancy_threshold} / {self.clamp_max}"
            )
        return self

    @property
    def hit(self) -> np.float32:
        return logodds(self.prob_hit)

    @property
    def miss(self) -> np.float32:
        return logodds(self.prob_miss)

    @property
    def lo_min(self) -> np.float32:
        return logodds(self.clamp_min)

    @property
    def lo_max(self) -> np.float32:
        return logodds(self.clamp_max)

    @property
    def lo_threshold(self) -> np.float32:
        return logodds(self.occupancy_threshold)

    def kernel_params(self) -> np.ndarray:
        """[hit, miss, min, max, threshold] as float32, the form the compiled kernels take."""
        return np.array(
            [self.hit, self.miss, self.lo_min, self.lo_max, self.lo_threshold], dtype=np.float32
        )
