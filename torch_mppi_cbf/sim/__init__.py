"""Simulation: scenarios, the executed plant, the closed loop and single-episode runs."""
