"""Camera tracking (``dpsr track``): poses of every frame, written as a track artifact."""
