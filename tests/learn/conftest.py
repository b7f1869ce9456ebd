from __future__ import annotations

from perloc.learn.negatives import NegativeConfig
from perloc.learn.train import TrainConfig

# a city this small spans about 150 m: negatives are the images farther than 40 m
SMALL_TRAIN = TrainConfig(negatives=NegativeConfig(radius=40.0, count=100), pvalue_k=100,
                          chunk=64)
