"""Simulator of the opti-acoustic tank with turbidity and exact ground truth."""
