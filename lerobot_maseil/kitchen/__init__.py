"""Franka Kitchen for LeRobot: subtask definitions, env, datasets and scripted expert."""
