"""The engine's own prompt tokenizer (host code): a sentencepiece model trained on the engine's text.

PaliGemma's tokenizer cannot be downloaded everywhere, and a 257k-entry vocabulary is far larger
than the ``micro`` and ``mid`` models need. This tokenizer is built from what the policy is ever
prompted with: the 16 tasks' instructions, every subgoal template of ``envs.vocab`` with every slot
value, the prompt template of ``policies.pi05.tokenizer`` and the integers 0..255 (pixel
coordinates and the 256 state bins), each integer one user-defined piece. Unknown characters (an
LLM planner's free text) fall back to UTF-8 bytes, so nothing maps to ``<unk>``. Ids follow
PaliGemma's tokenizer: pad 0, eos 1, bos 2, unk 3.

The model ships in the repository (``SHIPPED_MODEL``) beside the instruction list it was trained
from (``SHIPPED_INSTRUCTIONS``); ``python -m ledger_jax.train.tokenizer`` rebuilds both
(``--instructions-from-tasks`` re-enumerates the tasks' instructions, which compiles every task's
episode sampler). Training is deterministic: the same instruction list gives the same bytes.
"""
from __future__ import annotations

import argparse
import io
import itertools
import os
import sys
from typing import Iterable, List, Sequence

import numpy as np

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                      "policies", "pi05", "assets")
SHIPPED_MODEL = os.path.join(ASSETS, "ledger_tokenizer.model")
SHIPPED_INSTRUCTIONS = os.path.join(ASSETS, "ledger_tokenizer_instructions.txt")
VOCAB_SIZE = 1024
NUMBERS = tuple(str(i) for i in range(256))
CORPUS_SEED = 0


def task_instructions(seeds: Sequence[int] = (0, 7, 42)) -> List[str]:  # host
    """Every distinct instruction of every task over all splits' episodes of ``seeds``."""
    import jax
    import jax.numpy as jnp

    from envs.tasks import TASKS
    from envs.tasks.base import SPLITS

    out = set()
    for name in TASKS:
        task = TASKS[name]
        for split, n in SPLITS.items():
            seed = jnp.repeat(jnp.asarray(seeds, jnp.int32), n)
            index = jnp.tile(jnp.arange(n, dtype=jnp.int32), len(seeds))
            eps = jax.jit(jax.vmap(lambda s, i, sp=split: task.episode(sp, s, i)))(seed, index)
            eps = jax.device_get(eps)
            for i in range(seed.shape[0]):
                out.add(task.instruction(jax.tree.map(lambda x: np.asarray(x)[i], eps)))
    return sorted(out)


def subgoal_sentences() -> List[str]:
    """Every template with every slot value (coordinates left as ``<>``)."""
    from envs import vocab
    out = []
    for t in vocab.TEMPLATES:
        values = [vocab.SLOT_VALUES[s] for s in t.slots]
        for combo in itertools.product(*values):
            out.append(vocab.format_subgoal(t, **dict(zip(t.slots, combo))))
    return out


def corpus(instructions: Sequence[str], seed: int = CORPUS_SEED) -> List[str]:
    """Full prompts as the policy encodes them: each instruction with random subgoals (filled with
    random ``<y, x>``) or the empty subgoal, and a random 8-dim state."""
    from envs import vocab
    from policies.pi05.tokenizer import format_prompt

    rng = np.random.default_rng(seed)
    subgoals = subgoal_sentences()
    lines = []
    for k, ins in enumerate(instructions):
        for j in range(4):
            sg = "" if j == 0 else subgoals[int(rng.integers(len(subgoals)))]
            sg = vocab.fill_coords(sg, [tuple(rng.integers(0, 256, 2)) for _ in range(sg.count("<>"))])
            lines.append(format_prompt(ins, sg, rng.uniform(-1, 1, 8)))
    for sg in subgoals:  # every template sentence at least once
        sg = vocab.fill_coords(sg, [tuple(rng.integers(0, 256, 2)) for _ in range(sg.count("<>"))])
        lines.append(format_prompt(instructions[int(rng.integers(len(instructions)))], sg, rng.uniform(-1, 1, 8)))
    return lines


def train_model(lines: Iterable[str], vocab_size: int = VOCAB_SIZE) -> bytes:  # host
    """A BPE sentencepiece model of ``lines`` (deterministic: one thread, the corpus in a fixed order).

    BPE fills the whole vocabulary on this small corpus; a unigram model stopped at ~700 pieces
    and split common words ("pick up" -> "pick", "u", "p"), 1.5x longer prompts."""
    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(list(lines)), model_writer=buf, vocab_size=vocab_size, model_type="bpe",
        character_coverage=1.0, byte_fallback=True, user_defined_symbols=list(NUMBERS),
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, num_threads=1, hard_vocab_limit=False,
        split_digits=False, remove_extra_whitespaces=False, normalization_rule_name="identity",
        max_sentence_length=4096, minloglevel=2)
    return buf.getvalue()


def read_instructions(path: str = SHIPPED_INSTRUCTIONS) -> List[str]:  # host
    with open(path, encoding="utf-8") as f:
        return [line.rstrip("\n") for line in f if line.strip()]


def build(instructions: Sequence[str]) -> bytes:  # host
    return train_model(corpus(instructions))


def main(argv=None) -> int:  # host
    ap = argparse.ArgumentParser(prog="python -m ledger_jax.train.tokenizer", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=SHIPPED_MODEL, help="where the .model file goes")
    ap.add_argument("--instructions", default=SHIPPED_INSTRUCTIONS, help="instruction list (one per line)")
    ap.add_argument("--instructions-from-tasks", action="store_true",
                    help="re-enumerate the tasks' instructions first and write them to --instructions")
    args = ap.parse_args(argv)
    if args.instructions_from_tasks:
        ins = task_instructions()
        os.makedirs(os.path.dirname(os.path.abspath(args.instructions)), exist_ok=True)
        with open(args.instructions, "w", encoding="utf-8") as f:
            f.write("".join(i + "\n" for i in ins))
        print(f"{len(ins)} distinct instructions -> {args.instructions}")
    model = build(read_instructions(args.instructions))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "wb") as f:
        f.write(model)
    print(f"tokenizer ({len(model)} bytes) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
