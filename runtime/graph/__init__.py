"""graph/: the batch graph branch: event graph, voxel pooling, sampling, spline/LUT message
kernels, detection maps, the network, int8 layers and kernels. Rooms and what each may import:
docs/architecture.md.
"""
