"""Evaluation harness: the paper's few-shot and language protocols in simulation."""
