"""Transition data: collection from the environments, the on-disk format, sampling.

* :func:`collect` -- record transitions from a batched env with a collection policy.
* :class:`TransitionDataset` -- arrays ``obs``, ``action``, ``next_obs``, ``episode``; ``save`` /
  ``load`` of the chunked on-disk format; ``split`` into train / held-out by episode.
* :class:`SegmentSampler` -- random ``H``-step segments of single episodes for multi-step losses.
* :func:`from_arrays`, :func:`from_episodes`, :func:`read_transitions`, :func:`infer_variables`
  -- a user's own transitions (arrays, Minari-style episodes, ``.npz`` / CSV / Parquet files).
"""

from cdl.data.collect import collect, make_env
from cdl.data.dataset import SegmentSampler, TransitionDataset
from cdl.data.own import from_arrays, from_episodes, infer_variables, read_transitions

__all__ = [
    "SegmentSampler",
    "TransitionDataset",
    "collect",
    "from_arrays",
    "from_episodes",
    "infer_variables",
    "make_env",
    "read_transitions",
]
