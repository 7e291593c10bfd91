"""`python -m recipes.reach_weights`: weigh the far reaches of recorded pick demonstrations.

The sim IDM's gate failures sit at the edge of the arms' reach: on the held-out pick seeds, where
the target cube lies more than 0.55 m from the picking arm's base the IDM fed true futures closed
about half of its grasps, nearer ones about 95% (docs/training.md, "Far reaches"). Those layouts are
a quarter of every recording. This writes a `geact train --episode-weights` file
(geact_server/data/weights.py) that draws each far-reach demonstration `--weight` times as often.

Each episode's layout is rebuilt from its task and seed (robot_client.tasks; the scene is a pure
function of both): the seeds come from the folder's meta/recording.json, or, for a recording made
before that file existed, from `DIR:FIRST_SEED` (its episodes then used consecutive seeds, which
holds for a recording that kept every attempt). The task is recording.json's, else the folder's
name.

    python -m recipes.reach_weights --data runs/data3/pick-red-cube-left \\
        --data runs/data/pick-red-cube-left:1000000 --far 0.55 --weight 3 --out runs/far3.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from geact_proto.dataset import LeRobotReader

from geact_server.data.weights import write_episode_weights
from robot_client.experts.trajectory import BASES
from robot_client.tasks import get_task
from robot_client.tasks.base import PickGoal


def reach(task: str, seed: int) -> float:
    """Distance (m, in the table plane) from the picking arm's base to the target of `task` at `seed`."""
    ep = get_task(task).episode(seed)
    goal = ep.goal
    if not isinstance(goal, PickGoal) or goal.arm is None:
        raise ValueError(f"task {task!r}: expected a pick task with a named arm, got goal {goal!r}")
    xy = next(o.xy for o in ep.scene.objects if o.name == goal.obj)
    return float(np.linalg.norm(np.asarray(xy) - BASES[goal.arm]))


def episodes_of(spec: str) -> tuple[Path, str, list[int]]:
    """`DIR` or `DIR:FIRST_SEED` -> (folder, task, one seed per dataset episode)."""
    folder, _, first = spec.partition(":")
    root = Path(folder)
    n = len(LeRobotReader(root))
    rec = root / "meta" / "recording.json"
    if rec.is_file():
        doc = json.loads(rec.read_text())
        seeds = [int(e["seed"]) for e in doc["episodes"]]
        task = doc["task"]
    elif first:
        seeds, task = [int(first) + i for i in range(n)], root.name
    else:
        raise ValueError(f"--data {spec}: {rec} is missing; give the first seed of a recording that kept every "
                         f"attempt as DIR:FIRST_SEED")
    if len(seeds) != n:
        raise ValueError(f"--data {spec}: {len(seeds)} seeds for {n} episodes")
    return root, task, seeds


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m recipes.reach_weights", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", action="append", required=True, metavar="DIR[:FIRST_SEED]")
    ap.add_argument("--far", type=float, default=0.55, help="reach (m) beyond which an episode is weighed")
    ap.add_argument("--weight", type=int, default=3, help="draws of a far-reach episode per draw of another")
    ap.add_argument("--out", required=True, help="the weights file to write")
    a = ap.parse_args(argv)
    if a.weight < 0:
        ap.error(f"--weight: expected an integer >= 0, got {a.weight}")
    table, far_total, total = {}, 0, 0
    for spec in a.data:
        root, task, seeds = episodes_of(spec)
        far = {i: a.weight for i, s in enumerate(seeds) if reach(task, s) > a.far}
        table[str(root)] = far
        far_total, total = far_total + len(far), total + len(seeds)
        print(f"{root}: {task}, {len(far)} of {len(seeds)} episodes beyond {a.far} m", file=sys.stderr)
    why = (f"recipes.reach_weights --far {a.far} --weight {a.weight}: {far_total} of {total} episodes reach "
           f"beyond {a.far} m")
    write_episode_weights(a.out, table, why)
    print(json.dumps({"out": a.out, "far": far_total, "episodes": total}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
