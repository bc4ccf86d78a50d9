"""The GMLD descriptor model: KPConv-FPN backbone, keypoint-aware downsampling, plane-based
geometric transformer, losses and training (torch; CPU or CUDA by argument)."""
