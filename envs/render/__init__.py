"""JAX ray-cast rendering: RGB, depth, segmentation, projection, visibility, pixel rays, video.

Single-world functions on ``Renderer(scene, RenderConfig(...))``; batch worlds with ``jax.vmap`` at the
call site, or ``render_batch``. Files: ``renderer`` (the static tables, ``RenderConfig``), ``camera``
(cameras, projection, pixel rays, ray casts, visibility), ``perworld`` (one world's picture),
``batch`` (a batch's), ``capacity`` (work-list sizing), ``worklists`` (shared with ``fused``).
``annotate`` and ``write_mp4`` are host (NumPy/OpenCV) helpers.
"""
from envs.render.camera import Camera, mask_centroid_yx
from envs.render.renderer import RenderConfig, Renderer
from envs.render.video import annotate, write_mp4

__all__ = ["Camera", "RenderConfig", "Renderer", "mask_centroid_yx", "annotate", "write_mp4"]
