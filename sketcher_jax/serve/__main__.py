"""`python -m sketcher_jax.serve --policy DIR`: serve an exported policy over openpi's websocket protocol.

Robots use `openpi_client.WebsocketClientPolicy(host, port, api_key=...)`; each `infer(obs)` returns the
action chunk under "actions" plus mode / subtask / sketch / reasoning (see `sketcher_jax.serve.server`).

Observation keys (--obs-map, default "libero"; --obs-key SLOT=KEY overrides one slot):
  libero    base=observation/image  wrist=observation/wrist_image  state=observation/state  prompt=prompt
  aloha     base=images/cam_high    wrist=images/cam_left_wrist    state=state              prompt=prompt
  droid     base=observation/exterior_image_1_left  wrist=observation/wrist_image_left
            state=observation/joint_position,observation/gripper_position                   prompt=prompt
  sketcher  base=base_rgb  wrist=wrist_rgb  state=state  prompt=prompt
  FILE.json {"base": .., "wrist": .., "state": [..], "prompt": .., "reset": ..}
A key is a flat key first, else a "/"-separated path into nested maps; a true "reset" key (by default
"reset") starts a new episode, as a new connection or a changed prompt does.

Requests of several connections that arrive together (within --batch-wait-ms of the first) are served
by one batched model call of up to --max-batch requests; each connection keeps its own episode.
--max-batch 1 serves one request at a time.

With --editor the sketch editor (live mode) is at http://HOST:PORT/editor: every proposed sketch waits for
a person to edit and approve it (--approve-after S approves the proposal unchanged after S seconds;
"wait" waits for ever).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from sketcher_jax.agent import AgentConfig, PolicyError


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m sketcher_jax.serve",
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 2)[2],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policy", required=True, help="export directory (python -m train.export)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: localhost only)")
    p.add_argument("--port", type=int, default=8000, help="port (0: a free one, printed on start)")
    p.add_argument(
        "--api-key",
        default=os.environ.get("SKETCHER_API_KEY"),
        help="require 'Authorization: Api-Key KEY' (default: $SKETCHER_API_KEY; unset: no auth)",
    )
    p.add_argument("--obs-map", default="libero", help="observation key preset or JSON file (below)")
    p.add_argument("--obs-key", action="append", default=[], metavar="SLOT=KEY", help="override one slot")
    p.add_argument("--default-prompt", help="instruction for requests without a prompt")
    p.add_argument("--action-dim", type=int, help="action dims returned (default: from the norm stats)")
    p.add_argument("--replan-every", type=int, help="actions per returned chunk (default: the horizon)")
    p.add_argument(
        "--ground-sketch", action="store_true", help="re-ground each new sketch with stage 1's questions"
    )
    p.add_argument(
        "--max-reasoning-tokens", type=int, help="reasoning decode budget (default: the text length)"
    )
    p.add_argument(
        "--quantize", choices=("int8",), help="int8 weight-only Gemma trunk (models.quantize; off by default)"
    )
    p.add_argument("--temperature", type=float, default=0.0, help="reasoning decode temperature")
    p.add_argument("--max-frame-mb", type=float, default=16.0, help="larger requests get an error reply")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--max-batch",
        type=int,
        default=8,
        help="most requests served by one model call (default 8; 1: one at a time)",
    )
    p.add_argument(
        "--batch-wait-ms",
        type=float,
        default=5.0,
        help="how long a request waits for others to join its model call (default 5)",
    )
    p.add_argument("--editor", action="store_true", help="serve the live sketch editor at /editor")
    p.add_argument(
        "--approve-after",
        default="30",
        help="editor: seconds until a proposal is approved unchanged, or 'wait' (default 30)",
    )
    p.add_argument("--no-warmup", action="store_true", help="compile on the first request instead")
    p.add_argument("--log-level", default="INFO")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True
    )
    logging.getLogger("absl").setLevel(max(logging.WARNING, logging.getLogger().level))
    from sketcher_jax.agent import Policy
    from sketcher_jax.serve.protocol import observation_map
    from sketcher_jax.serve.server import PolicyServer, ServerConfig

    try:
        obs_map = observation_map(args.obs_map).override(args.obs_key)
        approve_after = None if args.approve_after == "wait" else float(args.approve_after)
        config = ServerConfig(
            host=args.host,
            port=args.port,
            api_key=args.api_key or None,
            obs_map=obs_map,
            max_frame_bytes=int(args.max_frame_mb * 2**20),
            hard_frame_bytes=max(int(args.max_frame_mb * 2**20), 64 * 2**20),
            default_prompt=args.default_prompt,
            action_dim=args.action_dim,
            agent=AgentConfig(
                replan_every=args.replan_every, temperature=args.temperature, ground_sketch=args.ground_sketch
            ),
            seed=args.seed,
            warmup=not args.no_warmup,
            max_batch=args.max_batch,
            batch_wait_ms=args.batch_wait_ms,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        policy = Policy.load(
            args.policy, max_reasoning_tokens=args.max_reasoning_tokens, quantize=args.quantize
        )
    except (PolicyError, FileNotFoundError, ValueError) as e:
        print(f"error: cannot load the policy at {args.policy}: {e}", file=sys.stderr)
        return 2
    editor = None
    if args.editor:
        from sketcher_jax.editor import EditorApp, LiveEditor

        editor = EditorApp(live=LiveEditor(approve_after=approve_after))
    server = PolicyServer(policy, config, editor=editor)
    if config.host not in ("127.0.0.1", "localhost", "::1") and config.api_key is None:
        logging.warning(
            "listening on %s without an API key: anyone who can reach it can drive the policy", args.host
        )
    return server.run_cli(args.host, args.port)


if __name__ == "__main__":
    sys.exit(main())
