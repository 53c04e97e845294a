"""Prompt tokenisation for pi0.5 (host code).

openpi's ``PaligemmaTokenizer.tokenize(prompt, state)`` (pi0.5 format) cleans the text
(strip, ``_`` -> space, newline -> space), discretises the *normalised* state into 256 bins
(``np.digitize(state, np.linspace(-1, 1, 257)[:-1]) - 1``) and encodes
``f"Task: {text}, State: {state_str};\\nAction: "`` with a BOS token, then right-pads with
zeros (mask False) or truncates to ``max_len``.

The RoboMME policy replaces that template with ``"Task: {instruction};\\nCurrent Subgoal:
{subgoal};\\nAction: "``. Keeping openpi's placement of the discretised state (``, State: ...``
right before the final ``;\\nAction: ``), the prompt the port encodes is::

    "Task: {instruction};\\nCurrent Subgoal: {subgoal}, State: {state_str};\\nAction: "

Instruction and subgoal are cleaned as openpi cleans its prompt; the template's own newlines stay.
An empty subgoal (the planner deferring to the policy's memory) keeps the line with empty text.
"""
from __future__ import annotations

import os
from typing import Optional, Sequence, Tuple

import numpy as np

ROBOMME_TEMPLATE = "Task: {instruction};\nCurrent Subgoal: {subgoal}, State: {state};\nAction: "


def clean_text(text: str) -> str:
    return text.strip().replace("_", " ").replace("\n", " ")


def discretize_state(state: np.ndarray) -> np.ndarray:
    """openpi's 256-bin discretisation of a normalised state (values below -1 give -1, as there)."""
    return np.digitize(np.asarray(state), bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1


def format_prompt(instruction: str, subgoal: str, state: Optional[np.ndarray],
                  template: str = ROBOMME_TEMPLATE) -> str:
    state_str = "" if state is None else " ".join(map(str, discretize_state(state)))
    return template.format(instruction=clean_text(instruction), subgoal=clean_text(subgoal or ""),
                           state=state_str)


class PromptTokenizer:
    """The PaliGemma sentencepiece model from a local path (it cannot be downloaded here)."""

    def __init__(self, model_path: str | os.PathLike, max_len: int, template: str = ROBOMME_TEMPLATE):
        import sentencepiece  # host-only dependency

        if not os.path.exists(model_path):
            raise FileNotFoundError(f"sentencepiece model not found: {model_path} "
                                    "(the PaliGemma tokenizer is gs://big_vision/paligemma_tokenizer.model)")
        with open(model_path, "rb") as f:
            self._sp = sentencepiece.SentencePieceProcessor(model_proto=f.read())
        self.max_len = max_len
        self.template = template
        self.vocab_size = self._sp.get_piece_size()

    def encode_text(self, text: str) -> Tuple[np.ndarray, np.ndarray]:
        """BOS + pieces of ``text``, padded/truncated to ``max_len`` like openpi."""
        tokens = self._sp.encode(text, add_bos=True)
        n = len(tokens)
        if n < self.max_len:
            mask = [True] * n + [False] * (self.max_len - n)
            tokens = tokens + [0] * (self.max_len - n)
        else:
            tokens, mask = tokens[: self.max_len], [True] * self.max_len
        return np.asarray(tokens, np.int32), np.asarray(mask, bool)

    def tokenize(self, instruction: str, subgoal: str, state: Optional[np.ndarray]):
        return self.encode_text(format_prompt(instruction, subgoal, state, self.template))

    def count(self, instruction: str, subgoal: str, state: Optional[np.ndarray]) -> int:
        """Tokens of the prompt before padding or truncation (BOS included)."""
        return len(self._sp.encode(format_prompt(instruction, subgoal, state, self.template), add_bos=True))

    def tokenize_batch(self, instructions: Sequence[str], subgoals: Sequence[str],
                       states: Optional[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
        if len(instructions) != len(subgoals):
            raise ValueError(f"instructions ({len(instructions)}) and subgoals ({len(subgoals)}) differ in length")
        out = [self.tokenize(i, s, None if states is None else states[b])
               for b, (i, s) in enumerate(zip(instructions, subgoals))]
        return np.stack([t for t, _ in out]), np.stack([m for _, m in out])
