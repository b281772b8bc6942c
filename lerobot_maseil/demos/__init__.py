"""Runnable demonstrations (`make demo-synthetic`; `make demo` runs `lerobot_maseil.experiments.kitchen_protocol`)."""
