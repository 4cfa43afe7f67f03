"""Rendering (``dpsr render``): views, depth maps and video from a fit artifact."""
