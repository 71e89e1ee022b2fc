"""Evaluation: the paper's score, PCP and PCK, and pictures of parses and filters."""
