"""The browser sketch editor: live correction of the agent's sketches and dataset annotation.

One page (editor.html, plain HTML/JS) served by the policy server (`python -m sketcher_jax.serve
--editor`, live mode) or by `python -m sketcher_jax.editor` (annotate mode, and live mode for agents
run in the same process). See `app` for the routes and messages, `live` and `annotate` for the modes.
"""

from sketcher_jax.editor.annotate import AnnotationError, AnnotationStore
from sketcher_jax.editor.app import EditorApp, EditorServer, page_html
from sketcher_jax.editor.live import LiveEditor, Proposal

__all__ = [
    "AnnotationError",
    "AnnotationStore",
    "EditorApp",
    "EditorServer",
    "LiveEditor",
    "Proposal",
    "page_html",
]
