"""SentencePiece tokenizer with the Action-Sketcher special tokens `<BOR>`, `<EOR>`, `<BOA>`.

`Tokenizer()` loads the small built-in model shipped in `sketcher_jax/assets/sketcher_sp.model`
(trained by `python -m sketcher_jax.text.build_tokenizer` on the project's own text). Its special ids are
fixed: pad=0, bos=1, eos=2, unk=3, <BOR>=4, <EOR>=5, <BOA>=6 (`BUILTIN_SPECIAL`).

`Tokenizer(path, special=...)` loads any SentencePiece model file; `Tokenizer.paligemma(path)` loads
PaliGemma's 257,152-piece vocabulary with `PALIGEMMA_SPECIAL`, which, like the official Action-Sketcher
release, reuses the location tokens `<loc1020>`, `<loc1021>`, `<loc1022>` (ids 257020-257022) as
<BOR>, <EOR>, <BOA>. A consequence of that reuse: PaliGemma's sentencepiece also turns the literal text
"<loc1020>" into id 257020, which `decode` then writes as "<BOR>".

Special tokens in text: `encode` splits the text on the literal strings "<BOR>", "<EOR>" and "<BOA>", emits
their configured ids and encodes the pieces between them with sentencepiece, so a special is never split
and never merged with its neighbours. pad/bos/eos are never read from text (use `add_bos`/`add_eos`);
`decode` drops them unless `skip_special=False`.

Number tokens (`numbers=N`, config `tokenizer_numbers`; off by default): every integer 0..N-1 written in
canonical form (no leading zero, not part of a longer digit run) is one token, with the ids after the
SentencePiece vocabulary (`vocab_size` = pieces + N); other digit runs stay per-digit pieces. Why: with
one token per digit, a coordinate is two decisions, and objects whose y differ by one grid row (e.g. box
tops at y = 22 and 29) share the first one, so the row is picked at the second digit. One token per
integer makes the coordinate one choice among pixel values, like PaliGemma's location tokens (measured in
RESULTS, session 17: it fixes the rows of stage-1 box answers, not yet the sketch's at CPU scale). Text
round-trips exactly with or without them.

Round trip: for models with byte fallback (the built-in one and PaliGemma's) and identity normalisation,
`decode(encode(s)) == s` for every str `s`. SentencePiece itself reads U+2581 ("▁") as a space; `encode`
therefore writes that one character as its three UTF-8 byte pieces so it survives the round trip.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import os
import re
from collections.abc import Iterable, Mapping

import numpy as np
import sentencepiece as spm

BOR = "<BOR>"
EOR = "<EOR>"
BOA = "<BOA>"
SPECIAL_STRINGS = (BOR, EOR, BOA)
# How `decode(..., skip_special=False)` writes pad/bos/eos; `encode` does not read these back.
CONTROL_STRINGS = {"pad": "<pad>", "bos": "<bos>", "eos": "<eos>"}

BUILTIN_MODEL = "sketcher_sp.model"
PALIGEMMA_VOCAB_SIZE = 257_152
_WHITESPACE_META = "\u2581"
_DIGITS = re.compile("([0-9]+)")  # not \d: Unicode digits stay ordinary text


class TokenizerError(ValueError):
    """A model file that cannot be used (corrupt, or inconsistent with the special-token config)."""


@dataclasses.dataclass(frozen=True)
class SpecialTokens:
    """Ids of the special tokens in a vocabulary.

    pad/bos/eos are sequence controls (never read from text); bor/eor/boa are the Action-Sketcher
    mode tokens: begin reasoning, end reasoning, begin action.
    """

    pad: int
    bos: int
    eos: int
    bor: int
    eor: int
    boa: int

    def __post_init__(self):
        for name, value in self.as_dict().items():
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise TypeError(f"SpecialTokens.{name} must be an int, got {type(value).__name__}")
            if value < 0:
                raise ValueError(f"SpecialTokens.{name} must be >= 0, got {value}")
            object.__setattr__(self, name, int(value))
        ids = list(self.as_dict().values())
        if len(set(ids)) != len(ids):
            raise ValueError(f"special token ids must be distinct, got {self.as_dict()}")

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def text_ids(self) -> dict[str, int]:
        """The specials that `encode` reads from text: literal string -> id."""
        return {BOR: self.bor, EOR: self.eor, BOA: self.boa}

    def check(self, vocab_size: int, where: str) -> None:
        """Raise `TokenizerError` (naming `where`) if an id does not fit the vocabulary."""
        for name, value in self.as_dict().items():
            if value >= vocab_size:
                raise TokenizerError(
                    f"{where}: special token {name}={value} is out of range for a vocabulary of {vocab_size}"
                )


# The built-in model: sentencepiece's pad/bos/eos/unk ids, then the mode tokens as control symbols.
BUILTIN_SPECIAL = SpecialTokens(pad=0, bos=1, eos=2, bor=4, eor=5, boa=6)
BUILTIN_UNK = 3
# PaliGemma's vocabulary (pad=0, eos=1, bos=2); the mode tokens reuse <loc1020>..<loc1022> as in the
# official Action-Sketcher release.
PALIGEMMA_SPECIAL = SpecialTokens(pad=0, bos=2, eos=1, bor=257_020, eor=257_021, boa=257_022)


def builtin_model_bytes() -> bytes:
    """The serialized built-in model from package data."""
    return _builtin_bytes()


@functools.cache
def _builtin_bytes() -> bytes:
    res = importlib.resources.files("sketcher_jax").joinpath("assets", BUILTIN_MODEL)
    try:
        return res.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(
            f"built-in tokenizer model missing: {res}; rebuild it with "
            "`python -m sketcher_jax.text.build_tokenizer`"
        ) from None


def _load_processor(data: bytes, where: str) -> spm.SentencePieceProcessor:
    sp = spm.SentencePieceProcessor()
    try:
        sp.LoadFromSerializedProto(data)
    except Exception as e:  # sentencepiece raises RuntimeError/OSError with C++ messages
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise TokenizerError(f"{where}: not a valid SentencePiece model file ({msg:.200})") from None
    if sp.GetPieceSize() <= 0:
        raise TokenizerError(f"{where}: SentencePiece model has an empty vocabulary")
    return sp


class Tokenizer:
    """Text <-> token ids over a SentencePiece model, with fixed special-token ids.

    Args:
      model_path: a SentencePiece `.model` file; None loads the built-in model.
      special: the special-token ids. None means `BUILTIN_SPECIAL` for the built-in model; for another
        file, pad/bos/eos come from the model and <BOR>/<EOR>/<BOA> from pieces of those names (an error
        if the model has none, pass `special=` then).
      numbers: N > 0 makes each integer 0..N-1 one token (ids `pieces + k`; see the module docstring).

    Attributes: `vocab_size`, `special`, `numbers`, and `pad_id`, `bos_id`, `eos_id`, `unk_id`, `bor_id`,
    `eor_id`, `boa_id`.
    """

    def __init__(
        self,
        model_path: str | os.PathLike | None = None,
        special: SpecialTokens | None = None,
        *,
        numbers: int = 0,
    ):
        if model_path is None:
            where = f"built-in model {BUILTIN_MODEL}"
            data = builtin_model_bytes()
        else:
            where = os.fspath(model_path)
            if not os.path.isfile(where):
                raise FileNotFoundError(f"SentencePiece model file not found: {where}")
            with open(where, "rb") as f:
                data = f.read()
        self._init(data, where, special, builtin=model_path is None, numbers=numbers)
        self.model_path = None if model_path is None else where

    @classmethod
    def paligemma(
        cls, model_path: str | os.PathLike, special: SpecialTokens = PALIGEMMA_SPECIAL, *, numbers: int = 0
    ) -> Tokenizer:
        """PaliGemma's tokenizer (e.g. `paligemma_tokenizer.model`) with the Action-Sketcher mapping."""
        tok = cls(model_path, special=special, numbers=numbers)
        if tok.pieces != PALIGEMMA_VOCAB_SIZE:
            raise TokenizerError(
                f"{model_path}: expected PaliGemma's {PALIGEMMA_VOCAB_SIZE}-piece vocabulary, "
                f"got {tok.pieces}; use Tokenizer(path, special=...) for other models"
            )
        return tok

    @classmethod
    def from_serialized(
        cls, data: bytes, special: SpecialTokens | None = None, *, numbers: int = 0
    ) -> Tokenizer:
        """A tokenizer from serialized model bytes (e.g. from a checkpoint)."""
        tok = cls.__new__(cls)
        tok._init(bytes(data), "serialized SentencePiece model", special, builtin=False, numbers=numbers)
        tok.model_path = None
        return tok

    def _init(
        self, data: bytes, where: str, special: SpecialTokens | None, builtin: bool, numbers: int = 0
    ) -> None:
        if isinstance(numbers, bool) or not isinstance(numbers, int | np.integer) or numbers < 0:
            raise ValueError(f"numbers must be an int >= 0 (integers with one token each), got {numbers!r}")
        sp = _load_processor(data, where)
        if special is None:
            special = BUILTIN_SPECIAL if builtin else _infer_special(sp, where)
        special.check(sp.GetPieceSize(), where)
        if builtin:
            _check_builtin(sp, special, where)
        self._sp = sp
        self._data = data
        self._where = where
        self.special = special
        self.pieces: int = sp.GetPieceSize()  # SentencePiece's own ids; number tokens follow them
        self.numbers: int = int(numbers)
        self.vocab_size: int = self.pieces + self.numbers
        self.pad_id, self.bos_id, self.eos_id = special.pad, special.bos, special.eos
        self.bor_id, self.eor_id, self.boa_id = special.bor, special.eor, special.boa
        self.unk_id: int = sp.unk_id()
        self._text_to_id = special.text_ids()
        self._id_to_text = {v: k for k, v in self._text_to_id.items()}
        self._control = {special.pad: "pad", special.bos: "bos", special.eos: "eos"}
        self._split = re.compile("(" + "|".join(re.escape(s) for s in SPECIAL_STRINGS) + ")")
        meta_bytes = [sp.PieceToId(f"<0x{b:02X}>") for b in _WHITESPACE_META.encode("utf-8")]
        has_bytes = all(sp.IsByte(i) for i in meta_bytes)
        self._meta_ids = meta_bytes if has_bytes else None

    # -- encoding ---------------------------------------------------------------------------------

    def encode(self, text: str, *, add_bos: bool = False, add_eos: bool = False) -> list[int]:
        """Token ids of `text`; the literal strings "<BOR>", "<EOR>", "<BOA>" become their special ids."""
        if not isinstance(text, str):
            raise TypeError(f"encode expects a str, got {type(text).__name__}")
        ids = [self.bos_id] if add_bos else []
        for part in self._split.split(text):
            special = self._text_to_id.get(part)
            if special is not None:
                ids.append(special)
            elif part:
                ids.extend(self._encode_plain(part))
        if add_eos:
            ids.append(self.eos_id)
        return ids

    def _encode_plain(self, text: str) -> list[int]:
        if not self.numbers:
            return self._encode_pieces(text)
        ids: list[int] = []
        for i, part in enumerate(_DIGITS.split(text)):
            if i % 2 and (part == "0" or part[0] != "0") and int(part) < self.numbers:
                ids.append(self.pieces + int(part))
            elif part:
                ids.extend(self._encode_pieces(part))
        return ids

    def _encode_pieces(self, text: str) -> list[int]:
        if self._meta_ids is None or _WHITESPACE_META not in text:
            return self._sp.EncodeAsIds(text)
        ids: list[int] = []
        for i, chunk in enumerate(text.split(_WHITESPACE_META)):
            if i:
                ids.extend(self._meta_ids)
            if chunk:
                ids.extend(self._sp.EncodeAsIds(chunk))
        return ids

    def contains_special(self, text: str) -> bool:
        """Whether `text` holds one of the literal special strings that `encode` maps to special ids."""
        return self._split.search(text) is not None

    # -- decoding ---------------------------------------------------------------------------------

    def decode(self, ids: Iterable[int] | np.ndarray, *, skip_special: bool = True) -> str:
        """Text of `ids`: <BOR>/<EOR>/<BOA> written as their strings; pad/bos/eos dropped.

        With `skip_special=False`, pad/bos/eos are written as "<pad>", "<bos>", "<eos>".
        """
        out: list[str] = []
        run: list[int] = []
        arr = np.asarray(ids) if hasattr(ids, "__array__") else np.asarray(list(ids))
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"decode expects integer ids, got dtype {arr.dtype}")
        for i in arr.reshape(-1).tolist():
            if not 0 <= i < self.vocab_size:
                raise ValueError(f"token id {i} out of range for a vocabulary of {self.vocab_size}")
            text = self._id_to_text.get(i) if i < self.pieces else str(i - self.pieces)
            control = self._control.get(i)
            if text is None and control is None:
                run.append(i)
                continue
            if control is not None and skip_special:
                continue
            if run:
                out.append(self._sp.DecodeIds(run))
                run = []
            out.append(text if text is not None else CONTROL_STRINGS[control])
        if run:
            out.append(self._sp.DecodeIds(run))
        return "".join(out)

    def id_to_piece(self, i: int) -> str:
        """The vocabulary piece of id `i` (the special's string for <BOR>/<EOR>/<BOA>)."""
        i = int(i)
        if i >= self.pieces:
            return str(i - self.pieces)
        return self._id_to_text.get(i) or self._sp.IdToPiece(i)

    # -- misc ---------------------------------------------------------------------------------------

    @property
    def serialized_model(self) -> bytes:
        """The model file's bytes (to store next to a checkpoint)."""
        return self._data

    def __len__(self) -> int:
        return self.vocab_size

    def __repr__(self) -> str:
        numbers = f", numbers={self.numbers}" if self.numbers else ""
        return f"Tokenizer({self._where!r}, vocab_size={self.vocab_size}, special={self.special}{numbers})"

    def __getstate__(self) -> Mapping:
        # SentencePieceProcessor is rebuilt from the model bytes (for multiprocess data loaders).
        return {
            "data": self._data,
            "where": self._where,
            "special": self.special,
            "path": self.model_path,
            "numbers": self.numbers,
        }

    def __setstate__(self, state: Mapping) -> None:
        numbers = state.get("numbers", 0)
        self._init(state["data"], state["where"], state["special"], builtin=False, numbers=numbers)
        self.model_path = state["path"]


def _infer_special(sp: spm.SentencePieceProcessor, where: str) -> SpecialTokens:
    """Specials of a model that names its own: pad/bos/eos from sentencepiece, mode tokens by piece."""
    ids = {"pad": sp.pad_id(), "bos": sp.bos_id(), "eos": sp.eos_id()}
    for name, piece in (("bor", BOR), ("eor", EOR), ("boa", BOA)):
        i = sp.PieceToId(piece)
        ids[name] = -1 if i == sp.unk_id() or sp.IdToPiece(i) != piece else i
    missing = [k for k, v in ids.items() if v < 0]
    if missing:
        raise TokenizerError(
            f"{where}: the model does not define special token(s) {', '.join(missing)}; pass "
            "special=SpecialTokens(...) (or use Tokenizer.paligemma for PaliGemma's vocabulary)"
        )
    return SpecialTokens(**ids)


def _check_builtin(sp: spm.SentencePieceProcessor, special: SpecialTokens, where: str) -> None:
    """The built-in model must have exactly the documented ids (guards against a stale asset)."""
    got = {
        "pad": sp.pad_id(),
        "bos": sp.bos_id(),
        "eos": sp.eos_id(),
        "unk": sp.unk_id(),
        "bor": sp.PieceToId(BOR),
        "eor": sp.PieceToId(EOR),
        "boa": sp.PieceToId(BOA),
    }
    want = {**special.as_dict(), "unk": BUILTIN_UNK}
    if special != BUILTIN_SPECIAL or got != want:
        raise TokenizerError(f"{where}: special ids {got} differ from the documented {want}")
