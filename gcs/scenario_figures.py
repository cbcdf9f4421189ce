"""Thesis-style figures of a scenario run (drawn with gcs.plots)."""

from __future__ import annotations


def draw(scn, data, out_dir: str, **kw) -> list[str]:
    return []
