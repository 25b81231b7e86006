"""Evaluation: the paper's metrics and the whonet-eval report."""
