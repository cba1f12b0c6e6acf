"""3D Gaussian mapping: a torch rasterizer, the Gaussian map, its training and its outputs."""
