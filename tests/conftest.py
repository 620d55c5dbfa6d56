"""Shared test setup: 8 fake CPU devices for sharding tests, set before jax initialises."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from hypothesis import settings  # noqa: E402

from sketcher_jax.cli import enable_compile_cache  # noqa: E402

# The CLIs' persistent compilation cache (~/.cache/sketcher_jax/jax_cache) for the test processes as well:
# the xdist workers and the CLI subprocesses of one run share what any of them compiled, and a second run
# loads instead of compiling. SKETCHER_COMPILE_CACHE=0 turns it off.
enable_compile_cache()

# CI runs a fixed set of examples so that a red build is reproducible.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
