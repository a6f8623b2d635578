"""A tqdm progress bar that can be switched off (JSON mode, workers, tests)."""

from __future__ import annotations


def progress_bar(total: int, enabled: bool = True, **kwargs):
    """tqdm(total=..., **kwargs); when not ``enabled``, tqdm's own disabled bar (update/close do nothing)."""
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, **kwargs)
