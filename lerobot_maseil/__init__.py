"""MASEIL for LeRobot: skills from unlabelled demonstrations, few-shot imitation by conjugate updates."""

__version__ = "0.1.0"
