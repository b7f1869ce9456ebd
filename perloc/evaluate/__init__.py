"""Evaluation: recall@K against baselines, tuning, figures and the report."""

from perloc.evaluate.baselines import LdaClassifiers, PcaWhitening, raw_similarities
from perloc.evaluate.evaluate import EvaluateOptions, evaluate_models
from perloc.evaluate.recall import MethodResult, recall_at_k
from perloc.evaluate.tune import grid_search

__all__ = ["EvaluateOptions", "LdaClassifiers", "MethodResult", "PcaWhitening",
           "evaluate_models", "grid_search", "raw_similarities", "recall_at_k"]
