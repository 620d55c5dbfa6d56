"""What every command-line entry point shares: quiet logs unless asked for, and user mistakes reported in
one line with exit code 2.

Quiet means our own one-line progress messages (loggers `sketcher_jax`, `train`, `mjx_envs`) and
warnings; the INFO chatter of Orbax, absl, grain and JAX's backend probe, and TensorFlow's C++ logs,
appear only with `--verbosity=1` or `SKETCHER_VERBOSITY=1`. A user error (bad flag, unknown config key
or variant, missing path, bad value: the exception types each CLI names) prints `prog: error: message`
and exits 2; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Callable, Iterator

VERBOSITY_ENV = "SKETCHER_VERBOSITY"
COMPILE_CACHE_ENV = "SKETCHER_COMPILE_CACHE"  # "0": off; a path: the cache directory
COMPILE_CACHE_DIR = "~/.cache/sketcher_jax/jax_cache"
# Mistakes about paths, whichever CLI meets them.
PATH_ERRORS = (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError)
OUR_LOGGERS = ("sketcher_jax", "train", "mjx_envs", "__main__")
_FORMAT = "%(asctime)s %(message)s"
_VERBOSE_FORMAT = "%(asctime)s %(levelname).1s %(name)s: %(message)s"


def env_verbosity() -> int:
    try:
        return int(os.environ.get(VERBOSITY_ENV, "0"))
    except ValueError:
        return 0


def setup(verbosity: int = 0, compile_cache: bool = True) -> None:
    """Logging as `setup_logging`, and JAX's persistent compilation cache (a second run of the same
    command loads its compiled programs instead of compiling them again)."""
    setup_logging(verbosity)
    if compile_cache:
        enable_compile_cache()


def enable_compile_cache() -> str | None:
    """Turns on JAX's persistent compilation cache in `COMPILE_CACHE_DIR` (or `$SKETCHER_COMPILE_CACHE`;
    "0" leaves it off). A command run again loads its programs instead of compiling them."""
    where = os.environ.get(COMPILE_CACHE_ENV, COMPILE_CACHE_DIR)
    if where in ("0", "", "off"):
        return None
    import jax

    path = os.path.expanduser(where)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the many small ones add up
    return path


def setup_logging(verbosity: int = 0) -> None:
    """Our loggers at INFO with a short format; the rest at WARNING unless `verbosity` >= 1 (or the env
    variable says so)."""
    verbose = max(verbosity, env_verbosity()) >= 1
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "0" if verbose else "2")
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.INFO if verbose else absl_logging.WARNING)
    root = logging.getLogger()
    for h in list(root.handlers):  # absl's (thread ids, file:line) or a library's basicConfig
        if isinstance(h, absl_logging.ABSLHandler) or type(h) is logging.StreamHandler:
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(_VERBOSE_FORMAT if verbose else _FORMAT, "%H:%M:%S"))
    root.addHandler(handler)
    root.setLevel(logging.INFO if verbose else logging.WARNING)
    for name in OUR_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO)


@contextlib.contextmanager
def silenced_stdout():
    """Swallows what a third-party import prints (MuJoCo's warp probe: we run MJX's JAX backend)."""
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        yield


def error_line(e: BaseException) -> str:
    """The message of a user error on one line: a config file's traceback reduced to its last line,
    ml_collections' repr-quoted "did you mean" unquoted."""
    text = str(e)
    if isinstance(e, KeyError) and len(e.args) == 1 and isinstance(e.args[0], str):
        text = e.args[0]
    if "Traceback (most recent call last)" in text:
        head = text.split("Traceback", 1)[0].strip().rstrip(":")
        tail = [line.strip() for line in text.splitlines() if line.strip()][-1]
        text = f"{head}: {tail}" if head else tail
    text = text.replace("\\n", " ").replace("\\'", "'")
    typo = re.search(r"'(\w+)'\W*Did you mean \"(\w+)\"", text)
    if typo:  # ml_collections: '\'num_train_stpes\'\nDid you mean "num_train_steps" instead of ...'
        return f"unknown config key {typo[1]!r}; did you mean {typo[2]!r}?"
    return re.sub(r"\s+", " ", text).strip()


def fail(prog: str, e: BaseException | str) -> int:
    print(f"{prog}: error: {e if isinstance(e, str) else error_line(e)}", file=sys.stderr)
    return 2


class ArgumentParser(argparse.ArgumentParser):
    """argparse with `--verbosity` and `--no-compile-cache`, whose usage errors are one line (the full
    usage stays in --help) and exit 2."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        add_arguments(self)

    def error(self, message: str):
        print(f"{self.prog}: error: {message} (see --help)", file=sys.stderr)
        sys.exit(2)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`--verbosity` and `--no-compile-cache`, read by `setup(args.verbosity, args.compile_cache)`."""
    parser.add_argument(
        "--verbosity", type=int, default=0, help="1: third-party INFO logs too (Orbax, absl, JAX)"
    )
    parser.add_argument(
        "--no-compile-cache",
        dest="compile_cache",
        action="store_false",
        help=f"do not use JAX's persistent compilation cache ({COMPILE_CACHE_DIR})",
    )


def guard(prog: str, fn: Callable[[], int | None], errors: tuple[type[BaseException], ...]) -> int:
    """Runs `fn`; a user error (`errors` or a path error) becomes one line on stderr and exit code 2."""
    try:
        return int(fn() or 0)
    except (*errors, *PATH_ERRORS) as e:
        return fail(prog, e)


def run_absl(main: Callable[[list[str]], int | None], errors: tuple[type[BaseException], ...]) -> None:
    """`absl.app.run(main)` with flag and config-file mistakes (unknown key, unknown variant, bad value)
    and `errors` raised by `main` reported in one line, exit code 2."""
    from absl import app, flags

    spec = getattr(sys.modules["__main__"], "__spec__", None)
    prog = spec.name if spec is not None else os.path.basename(sys.argv[0]).removesuffix(".py")

    def parse(args: list[str]) -> list[str]:
        # The argparse CLIs' spelling works here too (absl's own is --nocompile_cache).
        args = ["--nocompile_cache" if a == "--no-compile-cache" else a for a in args]
        try:
            rest = flags.FLAGS(args)
        except (flags.Error, AttributeError, KeyError, TypeError, ValueError, *PATH_ERRORS) as e:
            sys.exit(fail(prog, e))
        for name in flags.FLAGS:  # a config file that did not load: ml_collections defers the error
            value = flags.FLAGS[name].value
            error = vars(value).get("_error") if hasattr(value, "__dict__") else None
            if isinstance(error, OSError):
                last = [line.strip() for line in str(error).splitlines() if line.strip()][-1]
                sys.exit(fail(prog, f"--{name}: {last}"))
        return rest

    if "compile_cache" not in flags.FLAGS:
        flags.DEFINE_bool("compile_cache", True, f"JAX's persistent compilation cache ({COMPILE_CACHE_DIR})")

    def wrapped(args: list[str]) -> int:
        setup(flags.FLAGS["verbosity"].value, flags.FLAGS["compile_cache"].value)
        return guard(prog, lambda: main(args), errors)

    app.run(wrapped, flags_parser=parse)


@contextlib.contextmanager
def stop_on_signals(
    stop: threading.Event, log: logging.Logger, action: str = "stopping after the current step"
) -> Iterator[threading.Event]:
    """SIGTERM / SIGINT set `stop` while the block runs (a long loop then ends cleanly at its next step
    boundary: `train.main` saves a checkpoint, stage 0 exports its tower); `log` says so with `action`.
    The previous handlers are put back afterwards. Signals can only be handled on the main thread;
    elsewhere `stop` is still honoured when set by the caller."""
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, _frame):
        log.warning("signal %d: %s", signum, action)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def progress_bar(total: int | None, desc: str, unit: str, enabled: bool = True, **kwargs):
    """The tqdm bar every long phase shows on stderr (None when not `enabled`). Callers open it after
    their first, compiling step, so its rate and ETA are the steady ones."""
    if not enabled:
        return None
    from tqdm import tqdm

    if not sys.stderr.isatty():  # a log file keeps every redraw: one line every 30 s, not ten a second
        kwargs.setdefault("mininterval", 30.0)
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, **kwargs)
