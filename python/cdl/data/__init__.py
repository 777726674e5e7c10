"""Transition data: collection from the environments, the on-disk format, sampling.

* :func:`collect` -- record transitions from a batched env with a collection policy.
* :class:`TransitionDataset` -- arrays ``obs``, ``action``, ``next_obs``, ``episode``; ``save`` /
  ``load`` of the chunked on-disk format; ``split`` into train / held-out by episode.
* :class:`SegmentSampler` -- random ``H``-step segments of single episodes for multi-step losses.
"""

from cdl.data.collect import collect, make_env
from cdl.data.dataset import SegmentSampler, TransitionDataset

__all__ = [
    "SegmentSampler",
    "TransitionDataset",
    "collect",
    "make_env",
]
