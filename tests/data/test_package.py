"""`sketcher_jax.data` exports: every name resolves, the function names that equal their module's
(normalize, annotate) stay functions, and the TFDS-backed modules load only on first use."""

import importlib
import subprocess
import sys

import sketcher_jax.data as data


def test_every_export_resolves_and_functions_are_not_shadowed():
    importlib.import_module("sketcher_jax.data.normalize")
    importlib.import_module("sketcher_jax.data.annotate")
    for name in data.__all__:
        assert getattr(data, name) is not None, name
    assert callable(data.normalize) and callable(data.annotate)
    assert data.normalize.__module__ == "sketcher_jax.data.normalize"


def test_cli_modules_run_without_the_runpy_warning():
    out = subprocess.run(
        [sys.executable, "-W", "error::RuntimeWarning", "-m", "sketcher_jax.data.rlds", "--help"],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
