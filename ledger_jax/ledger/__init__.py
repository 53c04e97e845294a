"""The ledger: long-term object memory as jitted array ops over all episodes.

- :mod:`.intervals`: stationary intervals, whole-trajectory and streaming forms.
- :mod:`.queries`: co-location and the spatial queries built on it.
- :mod:`.boundaries`: step completion (grasp / release / press / arrive) from proprioception.
- :mod:`.tracker`: ``SimTracker`` (enumeration, recovery gate, covers, appearance events, faults).
- :mod:`.transcript`: the demonstration's action transcript (event log or a VLM captioner).
- :mod:`.memory`: the MEMORY JSON the planner reads (host).
"""
from ledger_jax.ledger.intervals import (Intervals, RestState, rest_init, rest_update, rest_view,
                                         stationary_intervals, stream_intervals)
from ledger_jax.ledger.queries import (colocated, covered_by, episode_queries, first_target, last_target,
                                       n_placements, nth_target, placed_onto, placement_counts, placement_rests,
                                       rest_targets)
from ledger_jax.ledger.boundaries import (BoundaryConfig, BoundaryState, begin_step, boundary_init, boundary_step,
                                          detect_events)
from ledger_jax.ledger.memory import memory_dict, memory_text
from ledger_jax.ledger.tracker import (APPEARANCE_KINDS, FaultModel, HostGate, SegmentationTracker, SimTracker,
                                       TrackerConfig, TrackObs, TrackState, describe, enumerate_tracks, observe,
                                       tracker_init, tracker_step, tracker_view)
from ledger_jax.ledger.transcript import (ERROR_KINDS, Captioner, Demonstration, EventLogCaptioner,
                                          OpenAICompatibleVLM, VideoVLMCaptioner, episode_seed, transcribe)
