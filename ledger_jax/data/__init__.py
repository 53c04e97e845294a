"""Demonstration datasets written by ``python -m ledger_jax.record``: readers of both formats, the
device re-render of the ``states`` format, normalisation statistics. See docs/DATASETS.md.

    ds = ledger_jax.data.open_dataset("runs/demos")
    ds.format, ds.info, ds.episodes, ds.res
    ds.norm_stats(), ds.samples(), ds.host_fields(samples), ds.images(samples, memory_index)
    frames = ds.device_source()            # states format: DeviceFrames (None for lerobot)
"""
from ledger_jax.data.dataset import Dataset, DatasetError, open_dataset

__all__ = ["Dataset", "DatasetError", "open_dataset"]
