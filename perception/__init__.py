"""Torch perception front-end (later issues)."""
