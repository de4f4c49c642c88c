"""Task catalogue (minimal first version: id resolution against the reference table)."""

from __future__ import annotations


def resolve_task_id(task: str) -> str:
    """Map a canonical id or ODRL's lower-case spelling to the canonical id."""
    from odrl_envs.scores import reference_scores

    by_lower = {t.lower(): t for t in reference_scores()}
    try:
        return by_lower[task.lower()]
    except KeyError:
        raise KeyError(f"unknown task {task!r}") from None
