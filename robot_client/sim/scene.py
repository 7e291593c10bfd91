"""Our own MJCF around the ALOHA arms: table, objects, containers, lights, cameras.

A scene is a frozen description (`SceneSpec`) turned into MJCF text; the arm bodies and meshes
are included from gym-aloha's asset folder untouched. Writing the world ourselves (instead of
including gym-aloha's scene.xml) is what lets lighting and the table texture vary per episode
for the out-of-distribution switches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import mujoco

from geact_proto import DT, IMAGE_SIZE

from robot_client.sim.assets import aloha_asset_dir
from robot_client.sim.meshes import DECIMATE, decimated

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.1, 0.1), "green": (0.1, 0.7, 0.15), "blue": (0.1, 0.25, 0.9),
    "yellow": (0.95, 0.85, 0.1), "orange": (1.0, 0.5, 0.05), "purple": (0.55, 0.15, 0.75),
    "white": (0.92, 0.92, 0.92), "pink": (1.0, 0.5, 0.7),
}

# 30 Hz control (paper sec. 3) with 16 physics substeps: 2.08 ms is close to MuJoCo's default
# 2 ms, which the gym-aloha gains were tuned at.
CONTROL_DT = DT
SUBSTEPS = 16
TIMESTEP = CONTROL_DT / SUBSTEPS

TABLE_TOP_Z = 0.0
TABLE_CENTRE = (0.0, 0.6)
TABLE_HALF = (0.8, 0.5)

# The head camera frames the workspace the way a real ALOHA's high camera does: above the table,
# slightly in front of the arms, looking down at the reach region. The earlier framing (0.8 m up,
# 78 degrees) showed the whole table, and a 4 cm cube covered ~8x8 of 256x384 pixels, a sliver of
# one 64x64-pixel CoAE token; here it covers ~16x16 and both grippers stay in view at home.
TOP_CAMERA_POS = (0.0, 0.34, 0.72)
TOP_CAMERA_TARGET = (0.0, 0.5)
TOP_CAMERA_FOVY = 52.0

Shape = Literal["box", "cylinder", "sphere"]


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable rigid object resting on the table. `half` is the half-extent per axis
    (box), (radius, radius, half-height) (cylinder) or (radius,)*3 (sphere)."""

    name: str
    shape: Shape
    colour: str
    half: tuple[float, float, float]
    xy: tuple[float, float]
    yaw: float = 0.0
    mass: float = 0.05

    def __post_init__(self) -> None:
        if self.colour not in COLOURS:
            raise ValueError(f"object {self.name}: colour must be one of {sorted(COLOURS)}, got {self.colour!r}")
        if self.shape not in ("box", "cylinder", "sphere"):
            raise ValueError(f"object {self.name}: shape must be box|cylinder|sphere, got {self.shape!r}")

    @property
    def height(self) -> float:
        return 2 * self.half[2]


@dataclass(frozen=True)
class ContainerSpec:
    """An open tray fixed to the table (no free joint, so placing into it is well defined)."""

    name: str
    colour: str
    inner_half: tuple[float, float]  # (x, y) half-extent of the floor inside the walls
    xy: tuple[float, float]
    wall_height: float = 0.03
    wall: float = 0.006


@dataclass(frozen=True)
class Lighting:
    """Directional lights; the OOD switch moves and dims them."""

    intensity: float = 0.35
    azimuth_deg: float = 0.0  # rotates all lights about the vertical
    ambient: float = 0.4


@dataclass(frozen=True)
class TableLook:
    rgb: tuple[float, float, float] = (0.25, 0.25, 0.27)
    checker: bool = False  # an OOD texture: a checker board instead of a plain colour
    checker_rgb: tuple[float, float, float] = (0.6, 0.5, 0.35)


@dataclass(frozen=True)
class SceneSpec:
    objects: tuple[ObjectSpec, ...] = ()
    containers: tuple[ContainerSpec, ...] = ()
    lighting: Lighting = field(default_factory=Lighting)
    table: TableLook = field(default_factory=TableLook)

    def __post_init__(self) -> None:
        names = [o.name for o in self.objects] + [c.name for c in self.containers]
        if len(set(names)) != len(names):
            raise ValueError(f"scene names must be unique, got {names}")


def _rgba(colour: str) -> str:
    r, g, b = COLOURS[colour]
    return f"{r} {g} {b} 1"


def _object_xml(o: ObjectSpec) -> str:
    hx, hy, hz = o.half
    size = {"box": f"{hx} {hy} {hz}", "cylinder": f"{hx} {hz}", "sphere": f"{hx}"}[o.shape]
    # condim 6 adds rolling friction so a sphere does not roll off the table; the friction and
    # solref match the ALOHA fingers' contact parameters so grasps are stable.
    condim = 6 if o.shape == "sphere" else 4
    qz, qw = math.sin(o.yaw / 2), math.cos(o.yaw / 2)
    # The arm include sets inertiagrouprange="4 5", so geoms in group 0 give no inertia: spell it out.
    ix, iy, iz = _inertia(o)
    return (f'<body name="{o.name}" pos="{o.xy[0]} {o.xy[1]} {TABLE_TOP_Z + hz + 0.001}" quat="{qw} 0 0 {qz}">'
            f'<freejoint name="{o.name}_joint"/><inertial pos="0 0 0" mass="{o.mass}" diaginertia="{ix} {iy} {iz}"/>'
            f'<geom name="{o.name}" type="{o.shape}" size="{size}" mass="{o.mass}" rgba="{_rgba(o.colour)}" '
            f'condim="{condim}" friction="1.5 0.01 0.001" solref="0.01 1" priority="1"/></body>')


def _inertia(o: ObjectSpec) -> tuple[float, float, float]:
    m, (hx, hy, hz) = o.mass, o.half
    if o.shape == "box":
        return (m * (hy**2 + hz**2) / 3, m * (hx**2 + hz**2) / 3, m * (hx**2 + hy**2) / 3)
    if o.shape == "cylinder":
        side = m * (3 * hx**2 + 4 * hz**2) / 12
        return (side, side, m * hx**2 / 2)
    return (0.4 * m * hx**2,) * 3


def _container_xml(c: ContainerSpec) -> str:
    ix, iy = c.inner_half
    w, h = c.wall, c.wall_height
    rgba = _rgba(c.colour)
    geoms = [f'<geom name="{c.name}" type="box" size="{ix + w} {iy + w} 0.003" pos="0 0 0.003" rgba="{rgba}"/>']
    for k, (px, py, sx, sy) in enumerate(((ix + w / 2, 0, w / 2, iy + w), (-ix - w / 2, 0, w / 2, iy + w),
                                          (0, iy + w / 2, ix, w / 2), (0, -iy - w / 2, ix, w / 2))):
        geoms.append(f'<geom name="{c.name}_wall{k}" type="box" size="{sx} {sy} {h / 2}" '
                     f'pos="{px} {py} {h / 2}" rgba="{rgba}"/>')
    return f'<body name="{c.name}" pos="{c.xy[0]} {c.xy[1]} {TABLE_TOP_Z}">{"".join(geoms)}</body>'


def _lights_xml(light: Lighting) -> str:
    out = []
    for k, az in enumerate((-135.0, -45.0, 90.0)):
        a = math.radians(az + light.azimuth_deg)
        d = (-math.cos(a), -math.sin(a), -1.0)
        i = light.intensity
        out.append(f'<light name="light{k}" directional="true" castshadow="false" diffuse="{i} {i} {i}" '
                   f'specular="0.2 0.2 0.2" pos="{-d[0]} {-d[1]} 1.5" dir="{d[0]} {d[1]} {d[2]}"/>')
    return "".join(out)


def _table_xml(t: TableLook) -> tuple[str, str]:
    r, g, b = t.rgb
    if t.checker:
        r2, g2, b2 = t.checker_rgb
        asset = (f'<texture name="table_tex" type="2d" builtin="checker" rgb1="{r} {g} {b}" rgb2="{r2} {g2} {b2}" '
                 f'width="256" height="256"/><material name="table_mat" texture="table_tex" texrepeat="8 6"/>')
    else:
        asset = f'<material name="table_mat" rgba="{r} {g} {b} 1"/>'
    (cx, cy), (hx, hy) = TABLE_CENTRE, TABLE_HALF
    geom = (f'<geom name="table" type="box" size="{hx} {hy} 0.02" pos="{cx} {cy} {TABLE_TOP_Z - 0.02}" '
            f'material="table_mat"/>')
    return asset, geom


def scene_xml(spec: SceneSpec) -> str:
    assets = aloha_asset_dir()
    table_asset, table_geom = _table_xml(spec.table)
    amb = spec.lighting.ambient
    return f"""<mujoco model="geact_aloha">
  <compiler meshdir="{assets}" angle="radian"/>
  <option timestep="{TIMESTEP}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <include file="{assets / 'vx300s_dependencies.xml'}"/>
  <visual><quality shadowsize="0" offsamples="0"/><headlight ambient="{amb} {amb} {amb}"/>
    <global offwidth="{IMAGE_SIZE[1]}" offheight="{IMAGE_SIZE[0]}"/></visual>
  <asset>{table_asset}</asset>
  <worldbody>
    {_lights_xml(spec.lighting)}
    {table_geom}
    <camera name="top" pos="{TOP_CAMERA_POS[0]} {TOP_CAMERA_POS[1]} {TOP_CAMERA_POS[2]}" fovy="{TOP_CAMERA_FOVY}"
            mode="targetbody" target="top_target"/>
    <body name="top_target" pos="{TOP_CAMERA_TARGET[0]} {TOP_CAMERA_TARGET[1]} 0"/>
    <include file="{assets / 'vx300s_left.xml'}"/>
    <include file="{assets / 'vx300s_right.xml'}"/>
    {"".join(_object_xml(o) for o in spec.objects)}
    {"".join(_container_xml(c) for c in spec.containers)}
  </worldbody>
  <actuator>{_actuators_xml()}</actuator>
</mujoco>"""


# (joint, kp, kv, force limit). gym-aloha's gains (kp 800/1600/800/10/50/20) sit on joints with
# frictionloss 30-60 N m, a steady-state error of 0.04 rad at the shoulder and 0.6 rad at the
# wrist: fine for its mocap end-effector sim, useless for joint-position control. We lower the
# friction (JOINT_FRICTION) and add damping (kv) instead, so targets are tracked to ~1 mm.
_ARM_ACTUATORS = (("waist", 800, 40, 150), ("shoulder", 1600, 80, 300), ("elbow", 800, 40, 100),
                  ("forearm_roll", 150, 6, 100), ("wrist_angle", 200, 8, 100), ("wrist_rotate", 80, 3, 100))
JOINT_FRICTION = 1.0
FINGER_KP, FINGER_KV = 800.0, 10.0


def _actuators_xml() -> str:
    out = []
    for side in ("left", "right"):
        for joint, kp, kv, force in _ARM_ACTUATORS:
            out.append(f'<position name="{side}_{joint}" joint="vx300s_{side}/{joint}" kp="{kp}" kv="{kv}" '
                       f'forcelimited="true" forcerange="-{force} {force}" ctrllimited="false"/>')
        for finger, rng in (("left_finger", "0.021 0.057"), ("right_finger", "-0.057 -0.021")):
            out.append(f'<position name="{side}_{finger}" joint="vx300s_{side}/{finger}" kp="{FINGER_KP}" '
                       f'kv="{FINGER_KV}" ctrlrange="{rng}" forcelimited="true" forcerange="-25 25"/>')
    return "".join(out)


# Pinch points between the fingertips, added with MjSpec because the arm bodies come from
# gym-aloha's files verbatim. The IK target and the "end-effector distance" of the stress tests.
PINCH_OFFSET = (0.13, 0.0, 0.0)  # between the finger pads (x 0.064..0.154)
WRIST_FOVY = 75.0


def build_model(spec: SceneSpec) -> mujoco.MjModel:
    mj = mujoco.MjSpec.from_string(scene_xml(spec))
    assets = aloha_asset_dir()
    for mesh in mj.meshes:
        if mesh.name in DECIMATE:
            verts, faces = decimated(str(assets / mesh.file), DECIMATE[mesh.name])
            mesh.file = ""
            mesh.uservert = list(verts)
            mesh.userface = list(faces)
    for joint in mj.joints:
        if joint.name.startswith("vx300s_"):
            joint.frictionloss = JOINT_FRICTION
    for side in ("left", "right"):
        # gym-aloha's wrist cameras have fovy 20 and see only the gripper housing; 75 degrees
        # shows the fingers and the object being approached, like a real ALOHA wrist camera.
        mj.camera(f"{side}_wrist").fovy = WRIST_FOVY
        body = mj.body(f"vx300s_{side}/gripper_link")
        body.add_site(name=f"{side}_pinch", pos=list(PINCH_OFFSET), size=[0.005, 0.005, 0.005],
                      rgba=[1, 0, 1, 0])
    return mj.compile()
