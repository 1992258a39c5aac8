"""Peers the tests serve with `python -m gam_peer serve-world / serve-planner`."""
