"""The geometry core: intrinsics and rays, RGB-D frames, batched point clouds, splatting, scene flow, next depth.

Pure torch (and numba for the fast paths); everything above it in pcflow
builds on these types. The public names are re-exported by ``pcflow``.
"""
