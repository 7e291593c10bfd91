"""Episodes of a task under a policy: what `robot_client simulate` runs."""

from __future__ import annotations

from dataclasses import dataclass

from robot_client.control.expert_policy import ExpertPolicy
from robot_client.control.loop import LoopConfig, SimLoop
from robot_client.control.metrics import EpisodeResult, summarize
from robot_client.control.policy import RemotePolicy, ScriptedPolicy
from robot_client.control.policy_choice import DEFAULT_SERVER, POLICIES, policy_label
from robot_client.sim.env import VIEWS, SimEnv
from robot_client.tasks import OOD, get_task

# The in-process experts read the sim, not pixels: they need no server and no rendering.
LOCAL_POLICIES = {"scripted": ScriptedPolicy, "expert": ExpertPolicy}


@dataclass(frozen=True)
class RunConfig:
    task: str
    policy: str = "remote"  # remote (the model behind server / zenoh / openpi) | scripted | expert
    server: str = DEFAULT_SERVER
    zenoh: str | None = None  # a Zenoh endpoint (e.g. tcp/127.0.0.1:7447): talk Zenoh, not HTTP
    secure: str | None = None  # with zenoh: the security profile folder (geact_proto/zsecurity.py)
    openpi: str | None = None  # HOST:PORT of an openpi websocket: talk through openpi-client
    episodes: int = 1
    seed: int = 0
    video: str | None = None
    loop: LoopConfig = LoopConfig()
    ood: OOD = OOD()
    timeout_s: float = 10.0
    token: str | None = None
    render: bool = True  # False: headless scripted/expert runs (black frames in the observation)
    return_future: bool = False
    rerun: str | None = None  # write a Rerun recording (.rrd) here
    rerun_spawn: bool = False  # and/or stream it to a Rerun viewer started for this run

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy: expected {'|'.join(POLICIES)}, got {self.policy!r}")
        if self.episodes < 1:
            raise ValueError(f"episodes: expected >= 1, got {self.episodes}")
        if self.policy == "remote" and not self.render:
            raise ValueError("a remote policy needs rendered views (render=True)")
        if self.secure is not None and not self.zenoh:
            raise ValueError(f"--secure {self.secure}: the secured bus is the Zenoh path; give --zenoh ENDPOINT too "
                             "(HTTP is guarded by its token, GEACT_API_TOKEN)")
        if self.openpi is not None:
            from robot_client.control.openpi_policy import parse_address
            parse_address(self.openpi)
            if self.policy != "remote" or self.zenoh:
                raise ValueError("--openpi drives a remote policy over openpi's websocket: not with --zenoh "
                                 "or --policy scripted|expert")
            if self.return_future:
                raise ValueError("--openpi: the openpi protocol carries no predicted frames (drop --future)")


def policy_client(server: str, zenoh: str | None, timeout_s: float, token: str | None, robot_id: str,
                  openpi: str | None = None, secure: str | None = None):
    """The remote policy's transport: openpi-client's websocket or Zenoh when given, else HTTP POST /act."""
    if openpi:
        from robot_client.control.openpi_policy import OpenpiPolicyClient
        return OpenpiPolicyClient(openpi, token=token, robot_id=robot_id)
    if zenoh:
        from geact_proto.client import ZenohPolicyClient
        return ZenohPolicyClient(zenoh, timeout=timeout_s, robot_id=robot_id, secure=secure)
    from geact_proto.client import HttpPolicyClient
    return HttpPolicyClient(server, timeout=timeout_s, token=token, robot_id=robot_id)


def _resolver(episode):
    return lambda instruction: episode.goal


def run_episode(cfg: RunConfig, seed: int, client=None, video=None, recorder=None) -> EpisodeResult:
    episode = get_task(cfg.task).episode(seed, cfg.ood)
    env = SimEnv(episode.scene, render=cfg.render or video is not None or recorder is not None)
    resolve = _resolver(episode)
    policy = (LOCAL_POLICIES[cfg.policy](env, resolve, seed=seed) if cfg.policy in LOCAL_POLICIES
              else RemotePolicy(client, return_future=cfg.return_future))
    loop = SimLoop(env, policy, resolve, cfg.loop, video=video, recorder=recorder)
    try:
        return loop.run(episode)
    finally:
        loop.close()
        env.close()


def run(cfg: RunConfig) -> dict:
    recorder = None
    if cfg.rerun or cfg.rerun_spawn:  # first: a missing SDK fails before anything starts
        from robot_client.control.rerun_log import RerunRecorder
        recorder = RerunRecorder(cfg.rerun, spawn=cfg.rerun_spawn,
                                 recording_name=f"{cfg.task} seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}")
    client = None
    if cfg.policy == "remote":
        client = policy_client(cfg.server, cfg.zenoh, cfg.timeout_s, cfg.token, cfg.loop.robot_id, cfg.openpi,
                               cfg.secure)
    video = None
    if cfg.video:
        from robot_client.control.video import VideoWriter
        video = VideoWriter(cfg.video, VIEWS, prediction_row=cfg.return_future)
    try:
        results = [run_episode(cfg, cfg.seed + k, client, video, recorder) for k in range(cfg.episodes)]
    finally:
        if recorder is not None:
            recorder.close()
        if video is not None:
            video.close()
        if client is not None:
            client.close()
    return {"policy": policy_label(cfg.policy, cfg.server, cfg.zenoh, cfg.openpi), **summarize(cfg.task, results)}
