"""JAX ray-cast rendering: RGB, depth, segmentation, projection, visibility, pixel rays, video.

Single-world functions on ``Renderer``; batch worlds with ``jax.vmap`` at the call site.
``annotate`` and ``write_mp4`` are host (NumPy/OpenCV) helpers.
"""
from envs.render.renderer import Camera, Renderer, mask_centroid_yx
from envs.render.video import annotate, write_mp4

__all__ = ["Camera", "Renderer", "mask_centroid_yx", "annotate", "write_mp4"]
