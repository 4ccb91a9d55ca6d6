"""Simulation: the robot, its controller, MJX and C MuJoCo rollouts, damage, start poses, rendering."""
