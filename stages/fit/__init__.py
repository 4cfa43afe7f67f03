"""Radiance-field fitting (``dpsr fit``): local VM fields trained on the frames, written as a fit artifact."""
