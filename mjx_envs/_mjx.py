"""`mujoco.mjx` imported without the two "Failed to import warp" lines that its Warp probe prints: this
suite runs MJX's JAX backend, which needs no Warp."""

from sketcher_jax.cli import silenced_stdout

with silenced_stdout():
    from mujoco import mjx

__all__ = ["mjx"]
