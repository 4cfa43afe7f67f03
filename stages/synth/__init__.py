"""Procedural large-scale scenes with exact ground truth (``dpsr synth``)."""
