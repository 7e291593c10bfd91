"""`robot_client` command line: list tasks, run episodes, run stress tests."""

from __future__ import annotations

import json
import logging
import os

import typer

from robot_client.control.policy_choice import DEFAULT_SERVER, choose_policy, policy_label
from robot_client.seeds import RECORD_SEED_BASE

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Simulated ALOHA robot for the GE-Act server (MuJoCo, 3 views at 256x384, 30 Hz).")


def _ood(text: str | None):
    from robot_client.tasks import OOD
    try:
        return OOD.parse(text) if text else OOD()
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--ood") from None


def _emit(summary: dict, as_json: bool) -> None:
    from robot_client.control.metrics import format_summary
    if as_json:
        keys = ("policy", "task", "episodes", "success_rate", "follow_score", "per_episode", "mean_steps",
                "latency_ms")
        print(json.dumps({k: summary[k] for k in keys if k in summary}))
    else:
        print(format_summary(summary))


@app.command()
def tasks(tag: str | None = typer.Option(None, help="only tasks with this tag or family"),
          as_json: bool = typer.Option(False, "--json")) -> None:
    """List the registered tasks with their family, tags and description."""
    from robot_client.tasks import all_tasks
    rows = all_tasks(tag)
    if as_json:
        print(json.dumps([{"name": t.name, "family": t.family, "tags": list(t.tags), "description": t.description,
                           "max_steps": t.max_steps} for t in rows]))
        return
    width = max(len(t.name) for t in rows) if rows else 0
    for t in rows:
        print(f"{t.name:<{width}}  {t.family:<9}  [{', '.join(t.tags)}]  {t.description}")


@app.command()
def simulate(task: str = typer.Option(..., "--task", help="a name from `robot_client tasks`"),
             policy: str | None = typer.Option(None, help="remote (default: the model behind --server, --zenoh "
                                                  "or --openpi) | expert (re-plans every chunk from the sim state; "
                                                  "pick family, the others run scripted) | scripted; the experts "
                                                  "run in-process and refuse a server address"),
             server: str | None = typer.Option(None, help="gateway URL (HTTP POST /act) [default: "
                                                  "http://127.0.0.1:8000]"),
             zenoh: str | None = typer.Option(None, help="Zenoh endpoint of the gateway (instead of HTTP)"),
             secure: str | None = typer.Option(None, metavar="DIR", help="with --zenoh: the security profile "
                                               "(`geact certs DIR`): TLS and this robot's own credentials"),
             openpi: str | None = typer.Option(None, help="HOST:PORT of an openpi websocket (the gateway's "
                                                  "--openpi-port): drive the robot through openpi-client's "
                                                  "WebsocketClientPolicy; implies --policy remote"),
             episodes: int = typer.Option(1, min=1), seed: int = typer.Option(0),
             video: str | None = typer.Option(None, help="write an MP4 of the three views here"),
             as_json: bool = typer.Option(False, "--json", help="print one JSON object"),
             async_mode: bool = typer.Option(False, "--async", help="the same as --execution blend"),
             execution: str = typer.Option("sync", help="how the next chunk takes over: sync (hold still for each "
                                           "chunk) | async (switch at arrival) | blend (prefetch, fade the overlap) | "
                                           "rtc (real-time chunking: send the rows still to run, the server "
                                           "continues them)"),
             delay_steps: str | None = typer.Option(None, metavar="D|auto", help="simulated inference delay in "
                                                    "control steps: the old chunk runs D more steps (sync: the arm "
                                                    "holds) before the reply applies; auto: each call's latency / "
                                                    "dt, rounded up [default: the real delay, paced]"),
             max_guidance: float = typer.Option(5.0, help="rtc: the guidance weight's clip beta (0: plain sampling)"),
             rtc_jacobian: str = typer.Option("identity", help="rtc: the guidance's Jacobian, identity (no backward "
                                              "pass; pins the frozen rows on the shipped model) or vjp (the paper's)"),
             execute_n: int | None = typer.Option(None, help="override the chunk's execute_n"),
             timeout: float = typer.Option(10.0, help="seconds per HTTP call"),
             token: str | None = typer.Option(None, envvar="GEACT_API_TOKEN"),
             ood: str | None = typer.Option(None, help="lighting,texture,distractors=N,positions=S"),
             future: bool = typer.Option(False, help="ask the server for predicted frames (shown in --video)"),
             headless: bool = typer.Option(False, help="scripted/expert only: skip rendering (black views)"),
             rerun: str | None = typer.Option(None, help="write a Rerun recording here (.rrd): views, imagined "
                                                 "frames, executed and planned actions, state, stage timings, "
                                                 "outcome; one timeline per episode (needs the `rerun` extra)"),
             rerun_spawn: bool = typer.Option(False, "--rerun-spawn", help="stream the same recording to a Rerun "
                                              "viewer started for this run (needs a display)")) -> None:
    """Run episodes of a task under the scripted expert, the re-planning expert or a remote GE-Act server."""
    from robot_client.control.execution import parse_delay
    from robot_client.control.loop import LoopConfig
    from robot_client.control.run import RunConfig, run
    from robot_client.tasks import get_task
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        get_task(task)
        loop = LoopConfig(async_mode=async_mode, execution=execution, delay_steps=parse_delay(delay_steps),
                          max_guidance=max_guidance, rtc_jacobian=rtc_jacobian, execute_n=execute_n)
        policy = choose_policy(policy, server, zenoh, openpi)
        cfg = RunConfig(task=task, policy=policy, server=server or DEFAULT_SERVER, zenoh=zenoh, secure=secure,
                        openpi=openpi,
                        episodes=episodes,
                        seed=seed, video=video,
                        loop=loop, ood=_ood(ood),
                        timeout_s=timeout, token=token, render=not headless, return_future=future,
                        rerun=rerun, rerun_spawn=rerun_spawn)
    except (KeyError, ValueError) as e:
        raise typer.BadParameter(str(e).strip("'\"")) from None
    if rerun or rerun_spawn:
        from robot_client.control.rerun_log import RerunMissing, import_rerun
        try:
            import_rerun()
        except RerunMissing as e:
            raise typer.BadParameter(str(e), param_hint="--rerun") from None
    summary = run(cfg)
    _emit(summary, as_json)
    if any(e.get("error") for e in summary["per_episode"]):
        raise typer.Exit(2)


@app.command()
def stress(scenario: str = typer.Option(..., help="target-switch | arm-switch | semantic-conflict"),
           policy: str | None = typer.Option(None, help="remote (default: the model behind --server or "
                                                "--zenoh) | scripted (in-process, refuses a server address)"),
           server: str | None = typer.Option(None, help="gateway URL [default: http://127.0.0.1:8000]"),
           zenoh: str | None = typer.Option(None, help="Zenoh endpoint of the gateway (instead of HTTP)"),
           trials: int = typer.Option(3, min=1), seed: int = typer.Option(0),
           as_json: bool = typer.Option(False, "--json"),
           async_mode: bool = typer.Option(False, "--async"),
           timeout: float = typer.Option(10.0), token: str | None = typer.Option(None, envvar="GEACT_API_TOKEN"),
           ood: str | None = typer.Option(None)) -> None:
    """Instruction-conflict stress tests (paper sec. 5.3.2); per trial: final instruction completed,
    time from each switch to redirection, contacts with the abandoned target."""
    from robot_client.control.loop import LoopConfig
    from robot_client.stress.harness import run_stress
    from robot_client.stress.scenarios import SCENARIOS
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    if scenario not in SCENARIOS:
        raise typer.BadParameter(f"expected one of {list(SCENARIOS)}", param_hint="--scenario")
    if policy not in (None, "scripted", "remote"):
        raise typer.BadParameter(f"expected scripted|remote, got {policy!r}", param_hint="--policy")
    try:
        policy = choose_policy(policy, server, zenoh)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--policy") from None
    client = None
    if policy == "remote":
        from robot_client.control.run import policy_client
        client = policy_client(server or DEFAULT_SERVER, zenoh, timeout, token, "sim")
    try:
        summary = run_stress(scenario, trials, seed, policy=policy, client=client,
                             loop_cfg=LoopConfig(async_mode=async_mode), ood=_ood(ood))
    finally:
        if client is not None:
            client.close()
    if not as_json:
        for e in summary["per_episode"]:
            for sw in e["extra"].get("switches", []):
                print(f"  seed {e['seed']}: switch at step {sw['step']} {sw['from_obj']} -> {sw['to_obj']}: "
                      f"redirected after {sw['redirect_s']} s, {sw['abandoned_contacts']} abandoned-target contacts")
    summary = {"policy": policy_label(policy, server, zenoh, None), **summary}
    _emit(summary, as_json)


@app.command()
def record(task: str = typer.Option(..., "--task", help="a name from `robot_client tasks`"),
           episodes: int = typer.Option(10, min=1),
           out: str = typer.Option(..., help="dataset folder: a new one, or an unfinished recording of this same "
                                   "command, which is continued after its last episode (e.g. after a kill)"),
           seed: int = typer.Option(RECORD_SEED_BASE, help="first seed; demonstrations use seeds >= "
                                    "RECORD_SEED_BASE, evaluation the ones below"),
           ood: str | None = typer.Option(None),
           keep_failures: bool = typer.Option(False, help="also keep episodes the expert failed"),
           lossless: bool = typer.Option(False, help="lossless video (bit-exact frames, larger files)"),
           as_json: bool = typer.Option(False, "--json")) -> None:
    """Record scripted-expert demonstrations as a LeRobot v3 dataset (the layout training reads). Each
    episode is committed as it finishes; rerunning the command continues an interrupted recording."""
    from rich.progress import Progress

    from robot_client.control.record import CannotContinue
    from robot_client.control.record import record as run_record
    from robot_client.tasks import get_task
    try:
        get_task(task)
    except KeyError as e:
        raise typer.BadParameter(str(e).strip("'\""), param_hint="--task") from None
    import sys
    import time

    t0 = time.monotonic()

    def line(kept: int) -> None:  # not a terminal (a log file, CI): one line per kept episode instead of a bar
        print(f"record {task}: {kept}/{episodes} episodes, {time.monotonic() - t0:.0f} s", file=sys.stderr,
              flush=True)

    with Progress(transient=True, disable=not sys.stderr.isatty()) as prog:
        bar = prog.add_task(f"record {task}", total=episodes)
        try:
            summary = run_record(task, episodes, out, seed, _ood(ood), only_success=not keep_failures,
                                 lossless=lossless,
                                 progress=(lambda k: prog.update(bar, completed=k)) if sys.stderr.isatty() else line)
        except CannotContinue as e:
            raise typer.BadParameter(str(e), param_hint="--out") from None
    if as_json:
        print(json.dumps(summary))
    else:
        print(f"wrote {len(summary['episodes'])} episodes ({sum(e['steps'] for e in summary['episodes'])} frames) "
              f"of {task} to {summary['out']} ({summary['attempts']} attempts"
              + (f"; continued after {summary['resumed']} episodes already there" if summary["resumed"] else "")
              + ")")


# typer (this app) only hands the words over; tyro parses them into EvalArgs (robot_client/eval/args.py),
# as geact's commands that run a config do (geact_server/tyro_cli.py, which robot_client, below
# geact_server, cannot import).
@app.command("eval", add_help_option=False, context_settings={"allow_extra_args": True,
                                                              "ignore_unknown_options": True})
def eval_(ctx: typer.Context) -> None:
    """Evaluate a remote GE-Act server (or, with --policy expert, the re-planning expert) on a fixed
    suite: success rate with 95% Wilson intervals, Follow Score, steps and call latency per task; writes
    results.json (schema geact-eval/1), results.md, results.png into --out. Exit status 2 when any
    episode ended with an error."""
    import inspect
    import sys
    from pathlib import Path

    import tyro

    from robot_client.eval import report
    from robot_client.eval.args import EvalArgs
    from robot_client.eval.progress import EvalProgress
    from robot_client.eval.run import run_suite

    token = os.environ.get("GEACT_API_TOKEN", "").strip()  # --token's default; the flag itself still wins
    a = tyro.cli(EvalArgs, args=[*(["--token", token] if token else []), *ctx.args], prog=ctx.command_path,
                 description=" ".join(inspect.cleandoc(eval_.__doc__).split()),
                 config=(tyro.conf.OmitArgPrefixes, tyro.conf.HelptextFromCommentsOff))  # tyro_cli.MARKERS
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        a.config.cases()
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    try:  # before the run, so a bad --out never costs a finished evaluation
        Path(a.out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise typer.BadParameter(f"expected a folder (created if missing), got {a.out!r}: {e.strerror}",
                                 param_hint="--out") from None
    with EvalProgress(sys.stderr) as progress:
        doc = run_suite(a.config, progress)
    paths = report.write(doc, a.out)
    if a.json:
        print(json.dumps(doc))
    else:
        print(report.markdown(doc))
    print("wrote " + ", ".join(str(p) for p in paths), file=sys.stderr)
    if any(r["errors"] for r in doc["tasks"]):
        raise typer.Exit(2)


if __name__ == "__main__":
    app()
