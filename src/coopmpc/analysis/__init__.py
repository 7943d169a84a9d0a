"""Analysis of a result: metrics (audited at every recorded point) and plots."""

from coopmpc.analysis.metrics import Metrics, compute_metrics, format_metrics

__all__ = ["Metrics", "compute_metrics", "format_metrics"]
