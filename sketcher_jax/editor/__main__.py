"""`python -m sketcher_jax.editor --dataset DIR`: annotate a dataset in the browser.

Opens http://HOST:PORT/editor (annotate mode): pick an episode, step through its frames, start subtasks
at frames ("Start subtask here" / "End selected here"), write each subtask's text, draw its Visual
Sketch on its keyframe, and save; the dataset folder is rewritten atomically in our schema. Only that
folder is read or written. For live correction of a running agent use
`python -m sketcher_jax.serve --policy DIR --editor` (or `EditorApp(live=LiveEditor())` in process).
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sketcher_jax.editor", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="dataset folder (python -m mjx_envs.generate --out DIR)")
    p.add_argument("--host", default="127.0.0.1", help="interface (default: localhost only)")
    p.add_argument("--port", type=int, default=8001, help="port (0: a free one)")
    p.add_argument("--api-key", help="require ?api_key=KEY on every editor request")
    args = p.parse_args(argv)
    from sketcher_jax.data.episodes import DatasetError
    from sketcher_jax.editor import EditorApp, EditorServer

    try:
        app = EditorApp(dataset=args.dataset)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return EditorServer(app, args.host, args.port, api_key=args.api_key).run_cli(args.host, args.port)


if __name__ == "__main__":
    sys.exit(main())
