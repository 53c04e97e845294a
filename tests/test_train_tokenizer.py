"""The engine's shipped prompt tokenizer: what it was built from, it encodes without falling back."""
import numpy as np
import pytest
import sentencepiece as spm

from envs import vocab
from ledger_jax.train import tokenizer as TOK
from policies.pi05 import PromptTokenizer
from policies.pi05.config import TOKENIZER_VOCAB, get_config
from policies.pi05.tokenizer import format_prompt


@pytest.fixture(scope="module")
def sp():
    return spm.SentencePieceProcessor(model_file=TOK.SHIPPED_MODEL)


def test_vocabulary_and_ids(sp):
    assert sp.get_piece_size() == TOKENIZER_VOCAB
    assert (sp.pad_id(), sp.eos_id(), sp.bos_id(), sp.unk_id()) == (0, 1, 2, 3)   # PaliGemma's ids
    for n in range(256):                        # coordinates and state bins: one piece each
        assert sp.encode(str(n)) in ([sp.piece_to_id(str(n))], [sp.piece_to_id("▁"), sp.piece_to_id(str(n))])


def test_every_prompt_piece_is_known(sp):
    """Instructions, every template with every slot value, coordinates: no byte fallback, no <unk>."""
    lines = TOK.read_instructions()
    lines += [vocab.fill_coords(s, [(255, 0)] * s.count("<>")) for s in TOK.subgoal_sentences()]
    for text in lines:
        ids = sp.encode(text)
        assert not any(sp.is_byte(i) or i == sp.unk_id() for i in ids), text
        assert sp.decode(ids) == text
    # an unseen word (an LLM planner's free text) still round-trips, through bytes
    ids = sp.encode("pick up the zyxwvq cube")
    assert any(sp.is_byte(i) for i in ids) and sp.decode(ids) == "pick up the zyxwvq cube"


def test_longest_prompt_fits_the_models():
    tok = PromptTokenizer(TOK.SHIPPED_MODEL, get_config("mid").max_token_len)
    ins = max(TOK.read_instructions(), key=len)
    sg = max((vocab.fill_coords(s, [(255, 255)] * s.count("<>")) for s in TOK.subgoal_sentences()), key=len)
    n = tok.count(ins, sg, np.full(8, 0.99))
    assert n <= get_config("micro").max_token_len == get_config("mid").max_token_len
    assert "Current Subgoal: " + sg in format_prompt(ins, sg, None)


def test_rebuilding_gives_the_shipped_model():
    with open(TOK.SHIPPED_MODEL, "rb") as f:
        assert TOK.build(TOK.read_instructions()) == f.read()
