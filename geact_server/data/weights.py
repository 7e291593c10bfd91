"""Episode weights: how often each demonstration is drawn, read from a JSON file (`geact train
--episode-weights F`).

    {"format": "geact-episode-weights/1",
     "weights": {"<dataset folder>": {"<episode index>": k, ...}, ...},
     "why": "free text, e.g. the rule and the command that wrote it"}

An episode of weight k contributes its samples k times to every epoch (0 leaves it out); episodes
not named weigh 1. It is how a team oversamples the demonstrations its policy fails on (the sim IDM's
far reaches, docs/training.md; recipes/reach_weights.py writes that file) without copying data.
Folders are matched to the run's `--data` folders by their resolved paths; a folder or an episode
that is not there is an error that names it, so a stale file cannot silently weigh nothing.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from geact_proto.atomic import replace_text

FORMAT = "geact-episode-weights/1"


def load_episode_weights(path: str | Path, sources: Sequence) -> dict[tuple[int, int], int]:
    """-> {(source index, episode): weight} for `build_index`; `sources` are the run's Sources."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"--episode-weights {path}: cannot read it as JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"--episode-weights {path}: format expected {FORMAT!r}, got {got!r}")
    table = doc.get("weights")
    if not isinstance(table, dict):
        raise ValueError(f"--episode-weights {path}: 'weights' expected an object of folders, got "
                         f"{type(table).__name__}")
    index = {Path(s.root).resolve(): i for i, s in enumerate(sources)}
    out: dict[tuple[int, int], int] = {}
    for folder, episodes in table.items():
        si = index.get(Path(folder).resolve())
        if si is None:
            raise ValueError(f"--episode-weights {path}: folder {folder!r} is not one of the run's --data "
                             f"folders {[str(s.root) for s in sources]}")
        n = len(sources[si].ds)
        if not isinstance(episodes, dict):
            raise ValueError(f"--episode-weights {path}: weights[{folder!r}] expected an object of "
                             f"episode -> weight, got {type(episodes).__name__}")
        for key, k in episodes.items():
            if not (str(key).isdigit() and int(key) < n):
                raise ValueError(f"--episode-weights {path}: weights[{folder!r}] episode expected 0..{n - 1}, "
                                 f"got {key!r}")
            if not isinstance(k, int) or isinstance(k, bool) or k < 0:
                raise ValueError(f"--episode-weights {path}: weights[{folder!r}][{key!r}] expected an integer "
                                 f">= 0, got {k!r}")
            out[(si, int(key))] = k
    return out


def write_episode_weights(path: str | Path, weights: dict[str, dict[int, int]], why: str) -> Path:
    """The inverse of `load_episode_weights` (folder -> episode -> weight), written atomically."""
    doc = {"format": FORMAT, "why": why,
           "weights": {str(f): {str(e): int(k) for e, k in sorted(eps.items())} for f, eps in weights.items()}}
    replace_text(Path(path), json.dumps(doc, indent=1) + "\n")
    return Path(path)
