import lerobot_maseil  # noqa: F401  (LeRobot imports plugins by distribution name; this registers MASEIL)
