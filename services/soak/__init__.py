"""Soak and chaos harness: `python -m services.soak --robots N --minutes M [--chaos] [--json]`.

services.soak.cli (arguments, progress, output) -> run.run_soak: stack (`geact serve` as a child),
observations (MuJoCo renders per robot), robots (HTTP and Zenoh clients), monitor (action topics,
the gateway's live workers, memory), chaos (SIGKILL and restart) -> report (numbers and invariants).
"""

from services.soak.chaos import ChaosSettings
from services.soak.run import SoakSettings, run_soak
from services.soak.stack import StackSettings

__all__ = ["ChaosSettings", "SoakSettings", "StackSettings", "run_soak"]
