"""The paper's real datasets, read in their published layouts.

One loader module per dataset (:mod:`~convitac.data.real.touch_and_go`,
:mod:`~convitac.data.real.objectfolder_real`, :mod:`~convitac.data.real.feeling_of_success`)
indexes the tree; :mod:`~convitac.data.real.registry` turns every loader into splits, a cache and
a ``verify`` report the same way, and registers each as a dataset.
"""

from convitac.data.real.registry import (
    LOADERS,
    cache_expectations,
    check_videos,
    format_problems,
    prepare,
    splits_for,
    verify,
)

__all__ = [
    "LOADERS",
    "cache_expectations",
    "check_videos",
    "format_problems",
    "prepare",
    "splits_for",
    "verify",
]
