"""`python -m benchmarks.chunking`: arguments, progress lines, the table on stdout."""

from __future__ import annotations

import argparse
import sys

HELP = """Run the pick suite's episodes under each execution mode (sync, async, blend, rtc: robot_client
--execution) and simulated inference delay D (robot_client --delay-steps), for the model and for the
re-planning scripted expert (the reference), and report success, the largest arm-joint step at a chunk
switch, the mean jerk of the commanded joints and the IDM stage's time (guided for rtc). Writes
results.json, table.md and chunking.png into --out.

CPU-heavy and timing-sensitive: every model episode renders three views per call and runs the whole
policy; IDM times mean something only on an otherwise idle machine."""


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.chunking", description=HELP,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: --preset with random weights)")
    ap.add_argument("--preset", default="debug", help="preset with RANDOM weights when no --checkpoint (default debug)")
    ap.add_argument("--server", default=None, help="a gateway URL: the model behind POST /act instead of in process")
    ap.add_argument("--policy", choices=("served",), default="served",
                    help="served: the model's own stages (Policy.act, or the gateway). oracle-future (true futures, "
                         "recipes/oracle.py) is not offered here: only geact_cli may import recipes")
    ap.add_argument("--episodes", type=int, default=3, help="held-out seeds per task (default 3)")
    ap.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--task", action="append", default=[], help="only these pick tasks (repeatable)")
    ap.add_argument("--executions", default="sync,async,blend,rtc", help="execution modes (default all four)")
    ap.add_argument("--delays", type=_ints, default=(0, 3, 6, 10), help="delays D in control steps (default 0,3,6,10)")
    ap.add_argument("--max-guidance", type=float, default=5.0, help="rtc's beta (default 5)")
    ap.add_argument("--rtc-jacobian", default="identity,vjp",
                    help="rtc's guidance Jacobian(s): one row per value (default identity,vjp)")
    ap.add_argument("--max-steps", type=int, default=None, help="cut every episode at this many steps")
    ap.add_argument("--no-expert", action="store_true", help="skip the scripted expert's reference rows")
    ap.add_argument("--torch-threads", type=int, default=1)
    ap.add_argument("--out", required=True, help="folder for results.json, table.md, chunking.png")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    from benchmarks.chunking import MatrixSettings, run_matrix
    from benchmarks.chunking.report import markdown, write

    a = parse(argv)
    try:
        s = MatrixSettings(checkpoint=a.checkpoint, preset=a.preset, server=a.server, episodes=a.episodes,
                           seed=a.seed, tasks=tuple(a.task),
                           executions=tuple(x.strip() for x in a.executions.split(",") if x.strip()),
                           delays=a.delays, max_guidance=a.max_guidance, max_steps=a.max_steps,
                           rtc_jacobians=tuple(x.strip() for x in a.rtc_jacobian.split(",") if x.strip()),
                           expert=not a.no_expert, torch_threads=a.torch_threads)
    except ValueError as e:
        print(f"python -m benchmarks.chunking: {e}", file=sys.stderr)
        return 2
    doc = run_matrix(s, progress=lambda line: print(line, file=sys.stderr, flush=True))
    paths = write(doc, a.out)
    print(markdown(doc))
    print("wrote " + ", ".join(str(p) for p in paths), file=sys.stderr)
    return 0
