"""Evaluation: the paper's score, PCP and PCK, detection of several people, and pictures of parses and filters."""
