"""Evaluation utilities: benchmark and test inputs for the planning kernels."""
