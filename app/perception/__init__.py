"""Perception: what the fixed RGB-D camera sees on the belt."""
