"""Flax-tree port of openpi's pi0.5 with the frame-sampling modulator.

Public names: ``Pi05Policy`` (the engine's policy ``pi05``), ``get_config`` / ``CONFIGS``,
``load_params`` / ``save_params`` (openpi orbax params directories), ``NormStats``,
``PromptTokenizer``. Model functions are in ``policies.pi05.model``.
"""
from policies.pi05.checkpoint import CheckpointError, NormStats, load_params, save_params
from policies.pi05.config import CONFIGS, Pi05Config, get_config
from policies.pi05.policy import CHUNK, EXECUTE, ROBOT_DIM, Pi05Policy
from policies.pi05.tokenizer import PromptTokenizer

__all__ = ["CHUNK", "CONFIGS", "EXECUTE", "ROBOT_DIM", "CheckpointError", "NormStats", "Pi05Config",
           "Pi05Policy", "PromptTokenizer", "get_config", "load_params", "save_params"]
