import lerobot_maseil.plugin  # noqa: F401  (LeRobot imports plugins by distribution name; this registers MASEIL)
