"""Experiments run as resumable stages of the real command-line tools (stages.py), one runner for all."""
