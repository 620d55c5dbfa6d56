"""Train the built-in SentencePiece model `sketcher_jax/assets/sketcher_sp.model`.

    python -m sketcher_jax.text.build_tokenizer [--out PATH] [--vocab-size N] [--seed S] [--samples N]

The training corpus is generated here, deterministically from `--seed`, by templates over the project's
own text: tabletop-manipulation instructions, subtask phrases, the prompt layout of `sequence.format_prefix`,
temporal and spatial reasoning and Visual Sketch JSON (`Sketch.to_json`, integer pixels 0..223), written
as full reasoning targets by `sequence.format_reasoning`. Training is single-threaded BPE over an in-memory
corpus with no input sampling, so the same arguments give byte-identical model files.

Model options: digits split one per token, byte fallback (no text is ever unknown), identity normalisation
and no dummy prefix or whitespace folding (text round-trips exactly), "\\n" as a piece of its own, and the
fixed special ids pad=0, bos=1, eos=2, unk=3, <BOR>=4, <EOR>=5, <BOA>=6 (control symbols, which
sentencepiece never produces from text; `Tokenizer.encode` maps the literal strings to them).
"""

from __future__ import annotations

import argparse
import io
import os
import random
import sys
from collections.abc import Sequence
from pathlib import Path

import sentencepiece as spm

from sketcher_jax.sketch import Rotation, Sketch
from sketcher_jax.text.sequence import format_prefix, format_reasoning
from sketcher_jax.text.tokenizer import BOA, BOR, BUILTIN_MODEL, BUILTIN_SPECIAL, BUILTIN_UNK, EOR

DEFAULT_VOCAB_SIZE = 1024
DEFAULT_SEED = 0
DEFAULT_SAMPLES = 6000
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "assets" / BUILTIN_MODEL
IMAGE_SIZE = 224

# -- vocabulary of the templates --------------------------------------------------------------------

COLORS = ("red", "blue", "green", "yellow", "orange", "purple", "pink", "black", "white", "brown", "gray")
BLOCKS = ("block", "cube", "brick")
ITEMS = (
    "block", "cube", "cup", "mug", "bowl", "plate", "spoon", "fork", "knife", "sponge", "towel", "can",
    "bottle", "banana", "apple", "carrot", "lemon", "tomato", "marker", "toy car", "teddy bear", "book",
    "ketchup", "alphabet soup", "cream cheese", "butter", "milk", "orange juice", "tomato sauce",
    "bbq sauce", "salad dressing", "chocolate pudding", "wine bottle", "moka pot", "frying pan",
)  # fmt: skip
CONTAINERS = ("plate", "bowl", "bin", "basket", "box", "tray", "drawer", "pot", "caddy", "cabinet")
FIXTURES = ("drawer", "cabinet door", "microwave", "oven", "faucet", "lid", "stove knob")
SIZES = ("small", "large", "big", "tall", "short")
RELATIONS = ("left of", "right of", "in front of", "behind", "next to", "on top of")
REFERRING = ("closest to", "farthest from", "next to", "nearest to")
ORDINALS = ("leftmost", "rightmost", "frontmost", "largest", "smallest", "tallest")
REGIONS = (
    "left", "right", "top", "bottom", "center", "top left", "top right", "bottom left", "bottom right",
    "upper half", "lower half",
)  # fmt: skip
VERBS_PICK = ("pick up", "grasp", "grab", "lift")
VERBS_PLACE = ("place", "put", "set", "drop")
MOTIONS = ("move", "push", "slide", "drag")
ROTATE = ("rotate", "turn", "twist")
REASONS = (
    "it is the next block in the colour order",
    "it is on top and free to move",
    "the target location is empty",
    "it is the object the instruction refers to",
    "the gripper is already holding it",
    "the path to the goal is clear",
    "the previous subtask is complete",
    "the drawer must be open before anything can go inside",
    "the cup has to be upright first",
    "it is closest to the gripper",
)


def _obj(rng: random.Random) -> str:
    name = rng.choice(ITEMS)
    r = rng.random()
    if r < 0.5:
        return f"{rng.choice(COLORS)} {name}"
    if r < 0.65:
        return f"{rng.choice(SIZES)} {name}"
    return name


def _the(rng: random.Random) -> str:
    return f"the {_obj(rng)}"


def _instruction(rng: random.Random) -> str:
    """A tabletop-manipulation instruction."""
    kind = rng.randrange(10)
    if kind == 0:
        colors = rng.sample(COLORS, rng.randint(2, 4))
        block = rng.choice(BLOCKS)
        order = rng.choice(("from bottom to top", "from top to bottom", "in this order"))
        return f"stack the {', '.join(colors[:-1])} and {colors[-1]} {block}s {order}"
    if kind == 1:
        return f"place {_the(rng)} {rng.choice(RELATIONS)} {_the(rng)}"
    if kind == 2:
        c = rng.sample(COLORS, 2)
        return f"put the {c[0]} cup on the {c[1]} plate"
    if kind == 3:
        return f"put the item {rng.choice(REFERRING)} {_the(rng)} in the {rng.choice(CONTAINERS)}"
    if kind == 4:
        return f"{rng.choice(VERBS_PICK)} the {rng.choice(ORDINALS)} {rng.choice(ITEMS)}"
    if kind == 5:
        verb, which = rng.choice(("open", "close")), rng.choice(("top", "middle", "bottom"))
        return f"{verb} the {which} {rng.choice(FIXTURES)}"
    if kind == 6:
        return f"{rng.choice(VERBS_PLACE)} {_the(rng)} in the {rng.choice(CONTAINERS)} and close it"
    if kind == 7:
        return f"{rng.choice(ROTATE)} {_the(rng)} {rng.choice(('clockwise', 'counterclockwise'))}"
    if kind == 8:
        return f"sort the {rng.choice(BLOCKS)}s by colour into the {rng.choice(CONTAINERS)}es"
    return f"{rng.choice(MOTIONS)} {_the(rng)} to the {rng.choice(REGIONS)} of the table"


def _subtask(rng: random.Random) -> str:
    """A subtask phrase."""
    kind = rng.randrange(7)
    if kind == 0:
        return f"{rng.choice(VERBS_PICK)} {_the(rng)}"
    if kind == 1:
        return f"{rng.choice(VERBS_PLACE)} it on {_the(rng)}"
    if kind == 2:
        return f"{rng.choice(VERBS_PLACE)} it in the {rng.choice(CONTAINERS)}"
    if kind == 3:
        return f"{rng.choice(VERBS_PLACE)} it {rng.choice(RELATIONS)} {_the(rng)}"
    if kind == 4:
        return f"{rng.choice(('open', 'close'))} the {rng.choice(FIXTURES)}"
    if kind == 5:
        return f"{rng.choice(ROTATE)} {_the(rng)} {rng.choice(('clockwise', 'counterclockwise'))}"
    return f"{rng.choice(MOTIONS)} {_the(rng)} {rng.choice(RELATIONS)} {_the(rng)}"


def _temporal(rng: random.Random, instruction: str, history: Sequence[str], nxt: str) -> str:
    if history:
        done = f"I have finished {' and '.join(history[-2:])}."
    else:
        done = rng.choice(("I have not done anything yet.", "Nothing has been done yet."))
    first = rng.choice(("The task is to", "The goal is to", "I need to"))
    return f"{first} {instruction}. {done} Next I should {nxt} because {rng.choice(REASONS)}."


def _spatial(rng: random.Random) -> str:
    a, b = _the(rng), _the(rng)
    parts = [f"{a.capitalize()} is at the {rng.choice(REGIONS)} of the image"]
    parts.append(rng.choice((f"{b} is {rng.choice(RELATIONS)} it", f"{b} is at the {rng.choice(REGIONS)}")))
    text = ", and ".join(parts) + "."
    extra = rng.choice(
        (
            f" The box marks {a} and the point marks the grasp location.",
            f" The arrow shows the motion from {a} to {b}.",
            f" The star marks where {a} should go.",
            " The dashed arrow shows the path around the obstacle.",
            f" The rotation arrow shows turning {a} {rng.choice(('clockwise', 'counterclockwise'))}.",
            "",
        )
    )
    return text + extra


def _xy(rng: random.Random) -> tuple[int, int]:
    return rng.randrange(IMAGE_SIZE), rng.randrange(IMAGE_SIZE)


def _box(rng: random.Random) -> tuple[int, int, int, int]:
    (x1, x2), (y1, y2) = sorted(rng.sample(range(IMAGE_SIZE), 2)), sorted(rng.sample(range(IMAGE_SIZE), 2))
    return x1, y1, x2, y2


def _sketch(rng: random.Random) -> Sketch:
    """A random Visual Sketch with integer pixel coordinates."""
    n = lambda p: rng.randint(1, 3) if rng.random() < p else 0  # noqa: E731
    rotations = [
        Rotation(rng.choice("xyz"), rng.choice(("cw", "ccw")), _xy(rng)) for _ in range(n(0.3))
    ]  # fmt: skip
    return Sketch(
        boxes=tuple(_box(rng) for _ in range(n(0.8))),
        points=tuple(_xy(rng) for _ in range(n(0.7))),
        star_points=tuple(_xy(rng) for _ in range(n(0.3))),
        arrows=tuple(_xy(rng) + _xy(rng) for _ in range(n(0.6))),
        jagged_arrows=tuple(_xy(rng) + _xy(rng) for _ in range(n(0.2))),
        rotations=tuple(rotations),
    )


def generate_corpus(seed: int = DEFAULT_SEED, samples: int = DEFAULT_SAMPLES) -> list[str]:
    """Deterministic training sentences (one line each) from `samples` template episodes."""
    rng = random.Random(seed)
    lines: list[str] = []
    for _ in range(samples):
        instruction = _instruction(rng)
        history = [_subtask(rng) for _ in range(rng.randrange(4))]
        current = _subtask(rng) if rng.random() < 0.8 else None
        nxt = _subtask(rng)
        lines.extend(
            format_prefix(instruction, history, current, dropped=int(rng.random() < 0.1)).splitlines()
        )
        reasoning = format_reasoning(
            _temporal(rng, instruction, history, nxt), nxt, _spatial(rng), _sketch(rng)
        )
        lines.extend(reasoning.splitlines())
        lines.append(f"{instruction}.")
    return lines


def train(lines: Sequence[str], vocab_size: int = DEFAULT_VOCAB_SIZE) -> bytes:
    """Train the model on `lines`; returns the serialized model."""
    out = io.BytesIO()
    spm.set_random_generator_seed(DEFAULT_SEED)  # BPE without sampling draws none; belt and braces
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(lines),
        model_writer=out,
        model_type="bpe",
        vocab_size=vocab_size,
        pad_id=BUILTIN_SPECIAL.pad,
        bos_id=BUILTIN_SPECIAL.bos,
        eos_id=BUILTIN_SPECIAL.eos,
        unk_id=BUILTIN_UNK,
        pad_piece="<pad>",
        bos_piece="<bos>",
        eos_piece="<eos>",
        unk_piece="<unk>",
        control_symbols=[BOR, EOR, BOA],  # ids 4, 5, 6: right after pad/bos/eos/unk
        user_defined_symbols=["\n"],
        byte_fallback=True,
        split_digits=True,
        character_coverage=1.0,
        normalization_rule_name="identity",
        add_dummy_prefix=False,
        remove_extra_whitespaces=False,
        allow_whitespace_only_pieces=True,
        input_sentence_size=0,
        shuffle_input_sentence=False,
        num_threads=1,
        minloglevel=2,
    )
    return out.getvalue()


def build(
    vocab_size: int = DEFAULT_VOCAB_SIZE, seed: int = DEFAULT_SEED, samples: int = DEFAULT_SAMPLES
) -> bytes:
    """The serialized built-in model for these arguments (the shipped one uses the defaults)."""
    return train(generate_corpus(seed, samples), vocab_size)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="model file to write")
    parser.add_argument("--vocab-size", type=int, default=DEFAULT_VOCAB_SIZE)
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="corpus seed")
    parser.add_argument(
        "--samples", type=int, default=DEFAULT_SAMPLES, help="template episodes in the corpus"
    )
    parser.add_argument("--corpus-out", type=Path, default=None, help="also write the corpus here")
    args = parser.parse_args(argv)
    lines = generate_corpus(args.seed, args.samples)
    if args.corpus_out is not None:
        args.corpus_out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    data = train(lines, args.vocab_size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_name(args.out.name + f".tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, args.out)

    from sketcher_jax.text.tokenizer import Tokenizer  # verify: loads, ids exact

    tok = Tokenizer.from_serialized(data)
    if tok.special != BUILTIN_SPECIAL or tok.unk_id != BUILTIN_UNK:
        raise SystemExit(f"{args.out}: unexpected special ids {tok.special}, unk={tok.unk_id}")
    print(f"wrote {args.out}: {len(data)} bytes, vocab {tok.vocab_size}, {len(lines)} corpus lines")
    return 0


if __name__ == "__main__":
    sys.exit(main())
