"""The one table of tasks; a wrong name fails with the closest match (docs/design.md section 5.2)."""

from __future__ import annotations

import difflib

from robot_client.tasks.base import TaskSpec

_TASKS: dict[str, TaskSpec] = {}


def register(spec: TaskSpec) -> TaskSpec:
    if spec.name in _TASKS:
        raise ValueError(f"task {spec.name!r} registered twice")
    _TASKS[spec.name] = spec
    return spec


def task_names() -> tuple[str, ...]:
    return tuple(_TASKS)


def all_tasks(tag: str | None = None) -> tuple[TaskSpec, ...]:
    return tuple(t for t in _TASKS.values() if tag is None or tag in t.tags or tag == t.family)


def get_task(name: str) -> TaskSpec:
    try:
        return _TASKS[name]
    except KeyError:
        close = difflib.get_close_matches(name, list(_TASKS), n=1, cutoff=0.4)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise KeyError(f"unknown task {name!r}{hint}; `robot_client tasks` lists all {len(_TASKS)}") from None
