"""Tokenizer: fixed special ids, special tokens in text, round trips, custom vocabularies, bad files."""

from __future__ import annotations

import io
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import sentencepiece as spm
from hypothesis import given, settings
from hypothesis import strategies as st

from sketcher_jax.text import build_tokenizer
from sketcher_jax.text.tokenizer import (
    BOA,
    BOR,
    BUILTIN_SPECIAL,
    EOR,
    PALIGEMMA_SPECIAL,
    SpecialTokens,
    Tokenizer,
    TokenizerError,
    builtin_model_bytes,
)

SHIPPED = Path(build_tokenizer.__file__).resolve().parent.parent / "assets" / "sketcher_sp.model"
SPECIAL_RE = re.compile("<BOR>|<EOR>|<BOA>")


@pytest.fixture(scope="module")
def tok() -> Tokenizer:
    return Tokenizer()


def _train_tiny(path: Path, **options) -> Path:
    """A tiny byte-fallback model (PaliGemma-like id order pad=0, eos=1, bos=2) written to `path`."""
    words = "pick up the red blue green block place it on plate cup left right of bin".split()
    rng = np.random.default_rng(0)
    lines = [" ".join(rng.choice(words, 6)) + f" [{i % 224}, {i * 7 % 224}]" for i in range(300)]
    out = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(lines),
        model_writer=out,
        model_type="bpe",
        vocab_size=320,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        byte_fallback=True,
        split_digits=True,
        normalization_rule_name="identity",
        add_dummy_prefix=False,
        remove_extra_whitespaces=False,
        num_threads=1,
        minloglevel=2,
        **options,
    )
    path.write_bytes(out.getvalue())
    return path


# -- the built-in model -----------------------------------------------------------------------------


def test_builtin_fixed_ids(tok):
    assert tok.special == BUILTIN_SPECIAL
    assert (tok.pad_id, tok.bos_id, tok.eos_id, tok.unk_id) == (0, 1, 2, 3)
    assert (tok.bor_id, tok.eor_id, tok.boa_id) == (4, 5, 6)
    assert [tok.id_to_piece(i) for i in range(7)] == ["<pad>", "<bos>", "<eos>", "<unk>", BOR, EOR, BOA]
    assert 1024 <= tok.vocab_size <= 2048
    assert tok.encode(f"{BOR}{EOR}{BOA}") == [4, 5, 6]
    assert tok.encode("hi", add_bos=True, add_eos=True) == [1, *tok.encode("hi"), 2]


def test_shipped_model_is_small_package_data():
    assert SHIPPED.is_file()
    assert SHIPPED.stat().st_size < 300_000
    assert builtin_model_bytes() == SHIPPED.read_bytes()
    # Loaded as an ordinary file, the ids are read from the model itself and agree.
    assert Tokenizer(SHIPPED).special == BUILTIN_SPECIAL


def test_shipped_model_equals_script_output(tmp_path):
    """The script is deterministic and the shipped file is what it produces (else rerun the script)."""
    out = tmp_path / "sp.model"
    assert build_tokenizer.main(["--out", str(out)]) == 0
    assert out.read_bytes() == SHIPPED.read_bytes(), "rerun `python -m sketcher_jax.text.build_tokenizer`"
    tok = Tokenizer(out)
    assert tok.special == BUILTIN_SPECIAL and tok.unk_id == 3


def test_corpus_is_seeded_and_covers_the_templates():
    a = build_tokenizer.generate_corpus(seed=3, samples=200)
    assert a == build_tokenizer.generate_corpus(seed=3, samples=200)
    assert a != build_tokenizer.generate_corpus(seed=4, samples=200)
    text = "\n".join(a)
    for needle in (
        "Task: ",
        "History: none",
        "Subtask: ",
        "Temporal: ",
        "Spatial: ",
        'Sketch: {"',
        "stack the",
    ):
        assert needle in text, needle


def test_digits_split(tok):
    for text in ("1234567890", " 224,", "[[12, 40, 56, 88]]", "x0y99"):
        ids = tok.encode(text)
        pieces = [tok.id_to_piece(i) for i in ids]
        assert tok.decode(ids) == text
        for p in pieces:
            assert not (any(c.isdigit() for c in p) and len(p.strip("\u2581")) > 1), (text, pieces)
    assert len(tok.encode("1234567890")) == 10


def test_sketch_json_tokenizes_compactly(tok):
    text = 'Sketch: {"bbox": [[12, 40, 56, 88]], "point": [[34, 64]], "arrow": [[34, 64, 150, 120]]}'
    ids = tok.encode(text)
    assert tok.unk_id not in ids
    assert len(ids) < len(text)  # learned pieces, not bytes


# -- special tokens in text -------------------------------------------------------------------------


def test_specials_inside_words_and_adjacent(tok):
    ids = tok.encode("ab<BOR>cd")
    assert ids == tok.encode("ab") + [4] + tok.encode("cd")
    assert tok.encode("<BOR><EOR><BOA><BOR>") == [4, 5, 6, 4]
    assert tok.encode("<<BOR>>") == tok.encode("<") + [4] + tok.encode(">")
    for not_special in ("<bor>", "<BO R>", "BOR", "<BOR", "<bos>", "<eos>", "<pad>", "<s>", "</s>"):
        ids = tok.encode(not_special)
        assert not set(ids) & {0, 1, 2, 4, 5, 6}, not_special
        assert tok.decode(ids) == not_special


def test_decode_specials(tok):
    ids = [1, *tok.encode("go"), 4, *tok.encode("think"), 5, 6, 2, 0, 0]
    assert tok.decode(ids) == "go<BOR>think<EOR><BOA>"
    assert tok.decode(np.asarray(ids, np.int32)) == "go<BOR>think<EOR><BOA>"
    assert tok.decode(ids, skip_special=False) == "<bos>go<BOR>think<EOR><BOA><eos><pad><pad>"
    assert tok.decode([]) == ""
    with pytest.raises(ValueError, match="out of range"):
        tok.decode([tok.vocab_size])
    with pytest.raises(ValueError, match="out of range"):
        tok.decode([-1])


_specials = st.sampled_from([BOR, EOR, BOA])
_texts = st.lists(st.one_of(st.text(max_size=30), _specials), max_size=8).map("".join)


@settings(max_examples=150, deadline=None)
@given(_texts)
def test_round_trip_any_text(tok, text):
    ids = tok.encode(text)
    assert tok.decode(ids) == text
    assert all(0 <= i < tok.vocab_size for i in ids)
    # Specials are never split and never produced from ordinary text.
    n_special = sum(i in (4, 5, 6) for i in ids)
    assert n_special == len(SPECIAL_RE.findall(text))
    assert not set(ids) & {0, 1, 2, 3}


@settings(max_examples=50, deadline=None)
@given(st.text(alphabet=st.characters(codec="utf-8", categories=["L", "N", "P", "S", "Z"]), max_size=40))
def test_round_trip_printable(tok, text):
    assert tok.decode(tok.encode(text)) == text


def test_whitespace_meta_character_round_trips(tok):
    # SentencePiece alone reads U+2581 as a space; the tokenizer writes it as bytes.
    for text in ("\u2581", "a\u2581b", " \u2581 ", "\u2581\u2581<BOR>\u2581"):
        assert tok.decode(tok.encode(text)) == text


def test_pickle(tok):
    again = pickle.loads(pickle.dumps(tok))
    assert again.special == tok.special and again.vocab_size == tok.vocab_size
    assert again.encode("put it<BOA>") == tok.encode("put it<BOA>")


# -- number tokens ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def num_tok() -> Tokenizer:
    return Tokenizer(numbers=128)


def test_number_tokens_one_id_per_integer(tok, num_tok):
    assert num_tok.pieces == tok.vocab_size and num_tok.vocab_size == tok.vocab_size + 128
    text = '{"bbox": [[45, 29, 53, 36]], "point": [[0, 127]]}'
    ids = num_tok.encode(text)
    numbers = [i - num_tok.pieces for i in ids if i >= num_tok.pieces]
    assert numbers == [45, 29, 53, 36, 0, 127]
    assert num_tok.decode(ids) == text
    assert [num_tok.id_to_piece(num_tok.pieces + k) for k in (0, 45)] == ["0", "45"]
    # The rest of the text tokenizes as without number tokens.
    pieces = [i for i in tok.encode(text) if not tok.id_to_piece(i).isdigit()]
    assert [i for i in ids if i < num_tok.pieces] == pieces


def test_number_tokens_leave_other_digit_runs_to_pieces(tok, num_tok):
    # beyond the range, with a leading zero, or Unicode digits: per-digit pieces, as before
    for text in ("128", "1234", "007", "05", "\u0663\u0664"):
        assert num_tok.encode(text) == tok.encode(text), text
    assert num_tok.encode("12.5") == [num_tok.pieces + 12, *tok.encode("."), num_tok.pieces + 5]
    assert num_tok.encode("<BOR>7<EOR>") == [4, num_tok.pieces + 7, 5]


@settings(max_examples=100, deadline=None)
@given(st.lists(st.one_of(st.text(max_size=12), st.integers(0, 300).map(str), _specials), max_size=10))
def test_number_tokens_round_trip(num_tok, parts):
    text = "".join(parts)
    ids = num_tok.encode(text)
    assert num_tok.decode(ids) == text
    assert all(0 <= i < num_tok.vocab_size for i in ids)


def test_number_tokens_pickle_and_bad_values(num_tok):
    again = pickle.loads(pickle.dumps(num_tok))
    assert again.numbers == 128 and again.encode("x 99") == num_tok.encode("x 99")
    assert Tokenizer.from_serialized(num_tok.serialized_model, numbers=128).vocab_size == num_tok.vocab_size
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="numbers must be an int >= 0"):
            Tokenizer(numbers=bad)


# -- other vocabularies -----------------------------------------------------------------------------


def test_custom_mapping_on_regular_pieces(tmp_path):
    """Like PaliGemma's <loc> reuse: specials mapped onto ordinary pieces of another vocabulary."""
    path = _train_tiny(tmp_path / "tiny.model")
    special = SpecialTokens(pad=0, bos=2, eos=1, bor=310, eor=311, boa=312)
    tok = Tokenizer(path, special=special)
    assert tok.vocab_size == 320 and tok.model_path == str(path)
    assert (tok.pad_id, tok.bos_id, tok.eos_id, tok.bor_id, tok.eor_id, tok.boa_id) == (
        0,
        2,
        1,
        310,
        311,
        312,
    )
    ids = tok.encode("pick<BOR>up<EOR><BOA>", add_bos=True, add_eos=True)
    assert ids[0] == 2 and ids[-1] == 1
    assert [i for i in ids if i in (310, 311, 312)] == [310, 311, 312]
    assert tok.decode(ids) == "pick<BOR>up<EOR><BOA>"
    assert tok.decode(tok.encode("日本 <BOR> \u2581")) == "日本 <BOR> \u2581"


def test_special_id_out_of_range(tmp_path):
    path = _train_tiny(tmp_path / "tiny.model")
    with pytest.raises(TokenizerError, match=r"tiny\.model.*bor=320.*320"):
        Tokenizer(path, special=SpecialTokens(pad=0, bos=2, eos=1, bor=320, eor=311, boa=312))
    with pytest.raises(TokenizerError, match="out of range"):
        Tokenizer.paligemma(path)


def test_special_tokens_validation():
    assert PALIGEMMA_SPECIAL.as_dict() == {
        "pad": 0, "bos": 2, "eos": 1, "bor": 257020, "eor": 257021, "boa": 257022,
    }  # fmt: skip
    with pytest.raises(ValueError, match="distinct"):
        SpecialTokens(pad=0, bos=1, eos=2, bor=4, eor=4, boa=6)
    with pytest.raises(ValueError, match=">= 0"):
        SpecialTokens(pad=-1, bos=1, eos=2, bor=4, eor=5, boa=6)
    with pytest.raises(TypeError):
        SpecialTokens(pad=0.0, bos=1, eos=2, bor=4, eor=5, boa=6)


def test_infers_specials_from_named_pieces(tmp_path):
    path = _train_tiny(tmp_path / "named.model", control_symbols=[BOA, EOR, BOR])
    assert Tokenizer(path).special == SpecialTokens(pad=0, bos=2, eos=1, bor=6, eor=5, boa=4)
    plain = _train_tiny(tmp_path / "plain.model")
    with pytest.raises(TokenizerError, match=r"plain\.model.*bor, eor, boa.*special="):
        Tokenizer(plain)


# -- bad files --------------------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.model"):
        Tokenizer(tmp_path / "nope.model")
    with pytest.raises(FileNotFoundError, match="nope.model"):
        Tokenizer.paligemma(tmp_path / "nope.model")


@pytest.mark.parametrize("content", [b"", b"not a sentencepiece model", b"\x00\x01\x02" * 100, "half"])
def test_corrupt_file(tmp_path, content):
    if content == "half":
        content = SHIPPED.read_bytes()[: SHIPPED.stat().st_size // 2]
    path = tmp_path / "bad.model"
    path.write_bytes(content)
    with pytest.raises(TokenizerError, match=r"bad\.model"):
        Tokenizer(path)
