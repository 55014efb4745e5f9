"""Experiments: the study runner (variants x seeds -> paired statistics) and its statistics."""
