"""The re-ranker stage: the CBP classifier trained on the frozen retriever's shortlists."""

from evpr.learning.training.rerank.config import RerankConfig, rerank_config

__all__ = ["RerankConfig", "rerank_config"]
