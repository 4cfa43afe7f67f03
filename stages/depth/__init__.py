"""Depth priors (``dpsr depth``): a ViT depth network (DPT family) and a weight-free geometric prior."""
