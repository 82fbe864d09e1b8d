"""Warp kernels of warp-accel, one module per structure; shared math in ``geometry``."""
