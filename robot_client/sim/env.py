"""One simulated episode world: physics at 30 Hz with substeps, contacts log, three camera views."""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from geact_proto import IMAGE_SIZE, get_embodiment

from robot_client.sim.robot import EMBODIMENT, HOME, SIDES, RobotIndex
from robot_client.sim.scene import SUBSTEPS, SceneSpec, build_model

VIEWS: tuple[str, ...] = get_embodiment(EMBODIMENT).views  # ("top", "left_wrist", "right_wrist")


# rad (gripper: normalized units) per 30 Hz tick = 6 rad/s: far above what the experts command.
MAX_JOINT_STEP = 0.2


@dataclass
class ContactLog:
    """What touched what so far in the episode: the follow checks read only this."""

    gripper: dict[str, set[str]] = field(default_factory=lambda: {s: set() for s in SIDES})  # side -> objects
    touch_steps: dict[str, list[int]] = field(default_factory=dict)  # object -> control steps a gripper touched it
    object_on: dict[str, set[str]] = field(default_factory=dict)  # object -> containers it touched


class SimEnv:
    def __init__(self, scene: SceneSpec, *, render: bool = True):
        self.scene = scene
        self.model = build_model(scene)
        self.data = mujoco.MjData(self.model)
        self.robot = RobotIndex(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._want_render = render
        self._index_geoms()
        self.reset()

    # ------------------------------------------------------------------ setup
    def _index_geoms(self) -> None:
        m = self.model
        self.geom_owner = np.full(m.ngeom, "", dtype=object)  # geom id -> object/container/gripper tag
        body_name = [m.body(i).name for i in range(m.nbody)]
        grip_root = {s: m.body(f"vx300s_{s}/gripper_link").id for s in SIDES}
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            # walk up to find a gripper root
            cur = b
            while cur != 0:
                for s, root in grip_root.items():
                    if cur == root:
                        self.geom_owner[g] = f"gripper:{s}"
                cur = m.body_parentid[cur]
        for o in self.scene.objects:
            self.geom_owner[m.geom(o.name).id] = f"object:{o.name}"
        for c in self.scene.containers:
            cid = m.body(c.name).id
            for g in np.nonzero(m.geom_bodyid == cid)[0]:
                self.geom_owner[g] = f"container:{c.name}"
        self.body_name = body_name

    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.robot.set_state(self.data, HOME)
        self.data.ctrl[:] = self.robot.to_ctrl(HOME)
        mujoco.mj_forward(self.model, self.data)
        # Objects start 1 mm above the table; the settled pose is the reference for lift/push checks.
        self.initial_pos = {o.name: self.object_pos(o.name) for o in self.scene.objects}
        self.initial_pos.update({o.name: self.initial_pos[o.name] - np.array([0, 0, 0.001])
                                 for o in self.scene.objects})
        self.contacts = ContactLog(object_on={o.name: set() for o in self.scene.objects})
        self.steps = 0
        self.last_action = HOME.copy()

    # ------------------------------------------------------------------ stepping
    def step(self, action: np.ndarray) -> None:
        """Apply one 14-dof joint-position target (clamped to joint limits, and rate-limited to
        MAX_JOINT_STEP per tick from the last target) for one 30 Hz tick. The rate limit is the
        safety layer a real arm's driver has: an untrained or faulty policy that jumps between
        extremes must not make the robot (or the physics) blow up."""
        prev = self.last_action
        action = self.robot.clamp(prev + np.clip(np.asarray(action, dtype=np.float32) - prev,
                                                 -MAX_JOINT_STEP, MAX_JOINT_STEP))
        self.last_action = action
        self.data.ctrl[:] = self.robot.to_ctrl(action)
        for _ in range(SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
            self._log_contacts()
        self.steps += 1

    def _log_contacts(self) -> None:
        n = self.data.ncon
        if n == 0:
            return
        pairs = self.data.contact.geom[:n]
        owners = self.geom_owner[pairs]
        for a, b in owners:
            if not a or not b or a == b:
                continue
            for x, y in ((a, b), (b, a)):
                if x.startswith("gripper:") and y.startswith("object:"):
                    self.contacts.gripper[x[8:]].add(y[7:])
                    steps = self.contacts.touch_steps.setdefault(y[7:], [])
                    if not steps or steps[-1] != self.steps:
                        steps.append(self.steps)
                elif x.startswith("object:") and y.startswith("container:"):
                    self.contacts.object_on[x[7:]].add(y[10:])

    def touching(self, a_tag: str, b_tag: str) -> bool:
        """Whether geoms owned by a_tag and b_tag are in contact right now."""
        n = self.data.ncon
        owners = self.geom_owner[self.data.contact.geom[:n]] if n else np.empty((0, 2), dtype=object)
        return any((x == a_tag and y == b_tag) or (x == b_tag and y == a_tag) for x, y in owners)

    def finger_contacts(self, side: str, obj: str) -> int:
        """How many of the two finger links of `side` touch `obj` (2 = a pinch grasp)."""
        m, d = self.model, self.data
        gid = m.geom(obj).id
        fingers = {m.body(f"vx300s_{side}/{f}_finger_link").id for f in ("left", "right")}
        hit = set()
        for c in d.contact[: d.ncon].geom if d.ncon else []:
            g1, g2 = int(c[0]), int(c[1])
            if gid in (g1, g2):
                other = g2 if g1 == gid else g1
                if m.geom_bodyid[other] in fingers:
                    hit.add(m.geom_bodyid[other])
        return len(hit)

    def warnings(self) -> dict[str, int]:
        """Non-zero MuJoCo warning counters (instability, contact overflow, bad qacc...)."""
        out = {}
        for k in range(len(self.data.warning)):
            n = int(self.data.warning[k].number)
            if n:
                out[mujoco.mjtWarning(k).name] = n
        return out

    # ------------------------------------------------------------------ queries
    def state(self) -> np.ndarray:
        return self.robot.state(self.data)

    def object_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def object_quat(self, name: str) -> np.ndarray:
        return self.data.body(name).xquat.copy()

    def pinch_pos(self, side: str) -> np.ndarray:
        return self.data.site(f"{side}_pinch").xpos.copy()

    @property
    def time(self) -> float:
        return self.data.time

    # ------------------------------------------------------------------ rendering
    @property
    def can_render(self) -> bool:
        return self._want_render

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            h, w = IMAGE_SIZE
            self._renderer = mujoco.Renderer(self.model, height=h, width=w)
            # Shadows cost ~35 ms per view on llvmpipe (docs/design.md section 3).
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._renderer

    def render(self) -> dict[str, np.ndarray]:
        """view -> uint8 [256, 384, 3], in the embodiment's view-slot order."""
        out = {}
        for view in VIEWS:
            self.renderer.update_scene(self.data, camera=view)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            out[view] = self.renderer.render().copy()
        return out

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
