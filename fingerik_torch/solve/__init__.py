"""Batched inverse kinematics: the exact solver, damped least squares, implicit gradients, amortized IK."""
