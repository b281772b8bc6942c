"""Runnable demonstrations (`make demo-synthetic`; `make demo` runs `lerobot_maseil.kitchen.protocol`)."""
