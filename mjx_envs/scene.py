"""The tabletop scene as MJCF written in code: a table, a Cartesian gripper, free objects (blocks, bars,
cups), static fixtures (plates, trays), two cameras.

World frame: origin at the centre of the table top (z = 0 is the table surface), x points away from
the robot (forward in the ego view), y points to the left of the ego view, z up.

Robot: one body `gripper` whose frame origin is the tool centre point (between the fingertips), moved by
slide joints `x`, `y`, `z` and a hinge `yaw`, plus two slide fingers `finger_l` / `finger_r` whose joint
value is the distance of the finger's inner face from the centre line. Position actuators track
absolute targets; see `mjx_envs.env` for the action layout.

Fixtures are mocap bodies `fix0..` (static, but placed per episode through `mjx.Data.mocap_pos`): a
plate is one thin box, a tray is four box walls around a visual-only floor (objects inside rest on the
table plane, so a tray adds no box-box floor contacts).

Only MJX-supported primitive pairs are used (plane/box/sphere/capsule; no cylinders). Collisions are
pruned with contype/conaffinity bits so that static geoms never pair with each other and fingers only
touch objects:

  static (table, fixtures): contype 1, conaffinity 0
  object:         contype 2, conaffinity 1 | 2 | 4
  finger:         contype 4, conaffinity 0
  visual only:    contype 0, conaffinity 0
"""

from __future__ import annotations

import dataclasses

import numpy as np

# name -> rgba; one <material> per colour (the ray-casting renderer needs materials).
COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.15, 0.15, 1.0),
    "green": (0.15, 0.70, 0.20, 1.0),
    "blue": (0.15, 0.30, 0.85, 1.0),
    "yellow": (0.90, 0.80, 0.10, 1.0),
    "purple": (0.55, 0.20, 0.70, 1.0),
    "orange": (0.95, 0.50, 0.10, 1.0),
}
COLOR_NAMES = tuple(COLORS)

# Geometry constants shared with the env and the expert.
FINGER_OPEN = 0.040  # finger inner-face offset when open (m)
FINGER_HALF = (0.010, 0.006, 0.020)  # finger box half-sizes (x, y-thickness, z)
FINGER_Z = 0.004  # finger box centre above the tool centre point
WORKSPACE_LO = (-0.30, -0.30, 0.0)
WORKSPACE_HI = (0.30, 0.30, 0.40)
HOME = (-0.05, 0.0, 0.20)  # initial tool centre point

EGO_CAMERA = "ego"
WRIST_CAMERA = "wrist"


@dataclasses.dataclass(frozen=True)
class BlockSpec:
    """A free box object: colour name, half-size (m); `length` (x half-size) makes it a bar, `height`
    (z half-size) a taller object, `marker` adds a visual-only white cap at its +x end so that its heading
    (not just its axis) is visible, `kind` names it in text ("cup"; default "bar" or "block") and a cup
    gets a visual-only dark opening on its top face."""

    color: str
    half: float
    length: float | None = None
    marker: bool = False
    height: float | None = None
    kind: str | None = None

    @property
    def size(self) -> tuple[float, float, float]:
        return (self.length or self.half, self.half, self.height or self.half)

    @property
    def noun(self) -> str:
        return self.kind or ("bar" if self.length else "block")

    @property
    def symmetry(self) -> float:
        """Yaw period of the grasp (rad): pi/2 for cubes, pi for bars."""
        return float(np.pi) if self.length else float(np.pi / 2)


BARS = (
    BlockSpec("red", 0.016, length=0.034, marker=True),
    BlockSpec("blue", 0.016, length=0.034, marker=True),
)

# A cup: a box a little taller than wide (a closed box grasps and stacks reliably; MJX-JAX has no
# cylinder-box contact), drawn with a dark opening on top.
CUP_HALF, CUP_HEIGHT = 0.018, 0.026


def cup(color: str) -> BlockSpec:
    return BlockSpec(color, CUP_HALF, height=CUP_HEIGHT, kind="cup")


@dataclasses.dataclass(frozen=True)
class FixtureSpec:
    """A static fixture placed per episode: `kind` "plate" (a thin box of half-sizes `half` = (x, y, z))
    or "tray" (walls of half-height `half[2]` and thickness `wall` around an inner area of half-sizes
    (x, y)); `noun` names it in text (a tray can be called a "bin")."""

    kind: str
    color: str
    half: tuple[float, float, float]
    wall: float = 0.006
    noun: str | None = None

    def __post_init__(self):
        if self.kind not in ("plate", "tray"):
            raise ValueError(f"fixture kind must be 'plate' or 'tray', got {self.kind!r}")

    @property
    def name(self) -> str:
        return self.noun or self.kind

    @property
    def footprint(self) -> tuple[float, float]:
        """Outer half-extent in x, y (m)."""
        extra = self.wall if self.kind == "tray" else 0.0
        return (self.half[0] + extra, self.half[1] + extra)

    @property
    def top(self) -> float:
        """Height of the surface an object rests on (plate top; a tray's floor is the table)."""
        return 2 * self.half[2] if self.kind == "plate" else 0.0


PLATE_HALF = (0.038, 0.038, 0.004)


def plate(color: str) -> FixtureSpec:
    return FixtureSpec("plate", color, PLATE_HALF)


# Default blocks: colour i has a fixed size, so the task picks sizes by picking colours.
DEFAULT_BLOCKS = (
    BlockSpec("red", 0.020),
    BlockSpec("green", 0.022),
    BlockSpec("blue", 0.019),
    BlockSpec("yellow", 0.021),
    BlockSpec("purple", 0.020),
    BlockSpec("orange", 0.018),
)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Scene knobs. Physics defaults are tuned for MJX: implicitfast, few solver iterations, pruned pairs."""

    blocks: tuple[BlockSpec, ...] = DEFAULT_BLOCKS[:4]
    fixtures: tuple[FixtureSpec, ...] = ()
    timestep: float = 0.005
    iterations: int = 5
    ls_iterations: int = 8
    max_geom_pairs: int = 10  # MJX broad phase: at most this many box-box pairs per step
    max_contact_points: int = 48  # MJX contact cap per condim group
    ego_pos: tuple[float, float, float] = (-0.42, 0.0, 0.46)
    ego_target: tuple[float, float, float] = (0.03, 0.0, 0.0)
    ego_fovy: float = 55.0
    wrist_pos: tuple[float, float, float] = (-0.05, 0.0, 0.018)  # in the gripper frame (tool centre point)
    wrist_target: tuple[float, float, float] = (0.03, 0.0, -0.03)
    wrist_fovy: float = 80.0


def look_at_xyaxes(pos, target) -> tuple[float, ...]:
    """MJCF `xyaxes` of a camera at `pos` looking at `target` (camera looks along -z, y is image-up)."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return (*x, *y)


def _f(v) -> str:
    return " ".join(f"{float(a):.6g}" for a in np.atleast_1d(v))


def _fixture_body(i: int, f: FixtureSpec) -> str:
    """Mocap body `fix{i}` at the table origin (reset places it): geom `fix{i}` (plate, or tray floor)."""
    hx, hy, hz = f.half
    static = 'contype="1" conaffinity="0"'
    visual = 'contype="0" conaffinity="0"'
    if f.kind == "plate":
        geoms = [
            f'<geom name="fix{i}" type="box" size="{_f(f.half)}" pos="0 0 {hz:g}" material="mat_{f.color}"'
            f" {static}/>"
        ]
    else:
        t = f.wall
        geoms = [
            f'<geom name="fix{i}" type="box" size="{_f((hx + t, hy + t, 0.001))}" pos="0 0 0.001"'
            f' material="mat_{f.color}" {visual}/>'
        ]
        walls = (
            ((hx + t / 2), 0, t / 2, hy + t),
            (-(hx + t / 2), 0, t / 2, hy + t),
            (0, hy + t / 2, hx + t, t / 2),
            (0, -(hy + t / 2), hx + t, t / 2),
        )
        for j, (x, y, sx, sy) in enumerate(walls):
            geoms.append(
                f'<geom name="fix{i}_wall{j}" type="box" size="{_f((sx, sy, hz))}"'
                f' pos="{_f((x, y, hz))}" material="mat_{f.color}" {static}/>'
            )
    body = "\n".join(f"      {g}" for g in geoms)
    return f'    <body name="fix{i}" mocap="true" pos="0 {0.3 + 0.2 * i:g} 0">\n{body}\n    </body>'


def build_mjcf(cfg: SceneConfig = SceneConfig()) -> str:
    """MJCF text of the scene; objects are bodies `obj0..` with one box geom `obj{i}` and a free joint,
    fixtures are mocap bodies `fix0..` (see `_fixture_body`)."""
    mats = "\n".join(f'    <material name="mat_{n}" rgba="{_f(c)}"/>' for n, c in COLORS.items())
    fh = FINGER_HALF
    blocks = []
    for i, b in enumerate(cfg.blocks):
        # Parked in a row; reset() places them.
        blocks.append(
            f'    <body name="obj{i}" pos="{_f((0.0, -0.2 + 0.08 * i, b.half))}">\n'
            f'      <freejoint name="obj{i}"/>\n'
            f'      <geom name="obj{i}" type="box" size="{_f(b.size)}" material="mat_{b.color}"'
            f' contype="2" conaffinity="7" mass="{0.06 * np.prod(b.size) / 0.02**3:.4g}"/>\n'
            + (
                f'      <geom name="obj{i}_marker" type="box"'
                f' size="{_f((0.006, 0.9 * b.half, 1.02 * b.half))}"'
                f' pos="{_f((b.size[0] - 0.006, 0, 0))}" material="mat_white" contype="0" conaffinity="0"'
                f' mass="0.001"/>\n'
                if b.marker
                else ""
            )
            + (
                f'      <geom name="obj{i}_opening" type="box"'
                f' size="{_f((0.75 * b.size[0], 0.75 * b.size[1], 0.0008))}" pos="0 0 {b.size[2]:g}"'
                f' material="mat_dark" contype="0" conaffinity="0" mass="0.001"/>\n'
                if b.kind == "cup"
                else ""
            )
            + "    </body>"
        )
    fingers = []
    for side, sign in (("l", 1.0), ("r", -1.0)):
        fingers.append(
            f'      <body name="finger_{side}" gravcomp="1">\n'
            f'        <joint name="finger_{side}" type="slide" axis="0 {sign:g} 0"'
            f' range="0 {FINGER_OPEN + 0.005}" armature="0.01" damping="2"/>\n'
            f'        <geom name="finger_{side}" type="box" size="{_f(fh)}"'
            f' pos="0 {sign * fh[1]:g} {FINGER_Z}" material="mat_gripper"'
            f' contype="4" conaffinity="0" mass="0.05" friction="1.5 0.02 0.001"/>\n'
            f"      </body>"
        )
    lo, hi = WORKSPACE_LO, WORKSPACE_HI
    finger_top = FINGER_Z + fh[2]
    xml = f"""<mujoco model="sketcher_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="implicitfast" iterations="{cfg.iterations}"
          ls_iterations="{cfg.ls_iterations}" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <custom>
    <numeric name="max_geom_pairs" data="{cfg.max_geom_pairs}"/>
    <numeric name="max_contact_points" data="{cfg.max_contact_points}"/>
  </custom>
  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.5 0.5 0.5"/></visual>
  <default>
    <geom friction="1.0 0.01 0.001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </default>
  <asset>
{mats}
    <material name="mat_table" rgba="0.62 0.50 0.38 1"/>
    <material name="mat_white" rgba="0.95 0.95 0.95 1"/>
    <material name="mat_gripper" rgba="0.25 0.25 0.28 1"/>
    <material name="mat_floor" rgba="0.30 0.32 0.35 1"/>
    <material name="mat_dark" rgba="0.12 0.10 0.09 1"/>
    <material name="mat_wood" rgba="0.45 0.30 0.18 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 0 1.5" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"/>
    <geom name="table" type="plane" size="0.45 0.45 0.01" material="mat_table" contype="1" conaffinity="0"/>
    <camera name="{EGO_CAMERA}" pos="{_f(cfg.ego_pos)}" fovy="{cfg.ego_fovy}"
            xyaxes="{_f(look_at_xyaxes(cfg.ego_pos, cfg.ego_target))}"/>
    <body name="gripper" pos="0 0 0" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="{lo[0]} {hi[0]}" armature="0.5" damping="5"/>
      <joint name="y" type="slide" axis="0 1 0" range="{lo[1]} {hi[1]}" armature="0.5" damping="5"/>
      <joint name="z" type="slide" axis="0 0 1" range="{lo[2]} {hi[2]}" armature="0.5" damping="5"/>
      <joint name="yaw" type="hinge" axis="0 0 1" range="-3.2 3.2" armature="0.02" damping="0.2"/>
      <geom name="palm" type="box" size="0.018 0.06 0.01" pos="0 0 {finger_top + 0.01}" material="mat_gripper"
            contype="0" conaffinity="0" mass="0.3"/>
      <geom name="mast" type="capsule" size="0.008" fromto="0 0 {finger_top + 0.02} 0 0 {finger_top + 0.5}"
            material="mat_gripper" contype="0" conaffinity="0" mass="0.05"/>
      <camera name="{WRIST_CAMERA}" pos="{_f(cfg.wrist_pos)}" fovy="{cfg.wrist_fovy}"
              xyaxes="{_f(look_at_xyaxes(cfg.wrist_pos, cfg.wrist_target))}"/>
{chr(10).join(fingers)}
    </body>
{chr(10).join(blocks)}
{chr(10).join(_fixture_body(i, f) for i, f in enumerate(cfg.fixtures))}
  </worldbody>
  <actuator>
    <position name="x" joint="x" kp="1500" kv="150" ctrlrange="{lo[0]} {hi[0]}" forcerange="-60 60"/>
    <position name="y" joint="y" kp="1500" kv="150" ctrlrange="{lo[1]} {hi[1]}" forcerange="-60 60"/>
    <position name="z" joint="z" kp="1500" kv="150" ctrlrange="{lo[2]} {hi[2]}" forcerange="-60 60"/>
    <position name="yaw" joint="yaw" kp="20" kv="2" ctrlrange="-3.2 3.2" forcerange="-5 5"/>
    <position name="finger_l" joint="finger_l" kp="400" ctrlrange="0 {FINGER_OPEN}" forcerange="-12 12"/>
    <position name="finger_r" joint="finger_r" kp="400" ctrlrange="0 {FINGER_OPEN}" forcerange="-12 12"/>
  </actuator>
</mujoco>
"""
    return xml


def build_model(cfg: SceneConfig = SceneConfig()):
    """Compiled `mujoco.MjModel` of the scene."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(cfg))
