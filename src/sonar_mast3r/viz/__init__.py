"""Visualisation: the rerun live viewer and static figures."""
