"""MJCF for the shared tabletop: a table, a position-controlled gripper, two cameras, and task props.

The gripper is a palm on three slide joints (x, y, z) with two slide fingers; everything it moves,
it moves through contacts. Tasks add their props with the helpers below and get one XML string.
Numbers come from a prototype that grasped 200 times without slipping (DESIGN section 9).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TABLE_Z = 0.0  # the table top is the z = 0 plane
TABLE_HALF = (0.5, 0.4, 0.02)
HOME = np.array([0.0, -0.05, 0.30])  # palm home position (fingertips ~0.25 m above the table)
WORKSPACE_LOW = np.array([-0.36, -0.30, 0.085])  # z: the lowest palm height, fingertips just above the table
WORKSPACE_HIGH = np.array([0.36, 0.30, 0.40])
# task suite v1: wide fingers that open far, so that a grasp aimed 3 cm off in x (the closing axis)
# or in y still closes on a 4 cm object (v0's 4.5 cm travel and 2.4 cm width failed beyond ~2 cm)
FINGER_OPEN = 0.065  # each finger's travel from the centre when fully open (gap 13 cm)
FINGER_HALF_WIDTH = 0.035  # each finger's half extent in y, across the closing axis (7 cm wide)
# objects a grasp may touch stand this far apart (centres, along x): an open finger 3 cm off
# (6.5 cm travel, 6 mm thick) stays clear of a neighbouring 4 cm object
GRASP_CLEARANCE = 0.13
CHUTE_RUN = 0.26  # a chute's ramp ends this far in front of its hole (add_chute)
CHUTE_HALF = 0.065  # the hole's half side: a block let go 3 cm off its centre still falls in
GRASP_Z_ABOVE = 0.047  # palm height above an object's centre when its centre is between the fingertips
PALM_MIN_Z = 0.086  # lowest useful palm height: fingertips 4 mm above the table
CUBE_HALF = 0.02  # the 4 cm objects
BUTTON_TRAVEL, BUTTON_CAP_HALF = 0.012, 0.012
BUTTON_CAP_Z = 0.022 + BUTTON_TRAVEL  # cap body above the button's base, at rest
BUTTON_PRESSED_Q = -0.008  # cap joint position below which a button counts as pressed


def in_chute(pos, hole_xy, half: float = CHUTE_HALF) -> bool:
    """Whether a position lies under the table inside a chute (add_chute): stored, and hidden."""
    x, y = hole_xy
    return bool(abs(pos[0] - x) < half and y - half - CHUTE_RUN < pos[1] < y + half and pos[2] < -0.03)


def over_hole(pos, hole_xy, half: float = CHUTE_HALF, height: float = 0.1) -> bool:
    """Whether a position lies in the column above a chute's hole, up to `height` over the table:
    an object here is going in."""
    return bool(abs(pos[0] - hole_xy[0]) < half and abs(pos[1] - hole_xy[1]) < half and -0.03 <= pos[2] < height)


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MuJoCo camera `xyaxes` for a camera at `pos` looking at `target` (cameras look along -z)."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    d = target - pos
    d /= np.linalg.norm(d)
    x = np.cross(d, up)
    x /= np.linalg.norm(x)
    y = np.cross(x, d)
    return " ".join(f"{v:.5f}" for v in (*x, *y))


def _v(a) -> str:
    return " ".join(f"{float(x):.5g}" for x in a)


@dataclass
class Scene:
    """Collects task props and emits the full MJCF."""

    image_size: int = 64
    bodies: list[str] = field(default_factory=list)
    equalities: list[str] = field(default_factory=list)
    actuators: list[str] = field(default_factory=list)
    extra_grippers: list[str] = field(default_factory=list)
    # the robot's fingers; a task may widen them (build) where its grasps need more slack than its
    # memory question is worth. A scripted partner's gripper keeps the defaults
    finger_open: float = FINGER_OPEN
    finger_half_width: float = FINGER_HALF_WIDTH
    table_hole: tuple[float, float, float] | None = None  # (x, y, half) of a chute's hole (add_chute)

    # --- props -------------------------------------------------------------------------------
    def add_cube(self, name: str, pos, rgba, half=CUBE_HALF, mass=0.05) -> None:
        self.bodies.append(
            f'<body name="{name}" pos="{_v(pos)}"><freejoint name="{name}_joint"/>'
            f'<geom name="{name}" type="box" size="{half} {half} {half}" rgba="{_v(rgba)}" mass="{mass}" '
            f'friction="1.2 0.01 0.001" condim="4"/></body>'
        )

    def add_pad(self, name: str, pos, radius: float, rgba, height=0.004) -> None:
        """A flat disc glued to the table (a plate, a goal area, a burner)."""
        self.bodies.append(
            f'<body name="{name}" pos="{_v(pos)}"><geom name="{name}" type="cylinder" '
            f'size="{radius} {height / 2}" pos="0 0 {height / 2}" rgba="{_v(rgba)}"/></body>'
        )

    def add_bin(self, name: str, pos, inner_half: float, wall_height: float, rgba, wall=0.01) -> None:
        """An open box fixed to the table: its walls hide what lies inside from low viewpoints."""
        h, w, z = inner_half, wall / 2, wall_height / 2
        walls = [((h + w, 0), (w, h + wall, z)), ((-h - w, 0), (w, h + wall, z)),
                 ((0, h + w), (h, w, z)), ((0, -h - w), (h, w, z))]
        geoms = "".join(
            f'<geom name="{name}_wall{i}" type="box" pos="{_v((*xy, z))}" size="{_v(size)}" rgba="{_v(rgba)}"/>'
            for i, (xy, size) in enumerate(walls)
        )
        floor = f'<geom name="{name}_floor" type="box" pos="0 0 0.002" size="{h} {h} 0.002" rgba="{_v(rgba)}"/>'
        self.bodies.append(f'<body name="{name}" pos="{_v(pos)}">{geoms}{floor}</body>')

    def add_cover(self, name: str, pos, half: float, height: float, rgba, knob_half=0.012, mass=0.06) -> None:
        """An upside-down opaque box with a knob on top, held by a weld to a mocap 'lowerer'.

        The task lowers the mocap body, then switches the weld off so the cover rests freely on
        the table and the gripper can lift it by its knob.
        """
        t = 0.006  # wall thickness
        hz = height / 2
        parts = [((0, 0, height - t / 2), (half, half, t / 2))]
        parts += [((half - t / 2, 0, hz), (t / 2, half, hz)), ((-half + t / 2, 0, hz), (t / 2, half, hz)),
                  ((0, half - t / 2, hz), (half, t / 2, hz)), ((0, -half + t / 2, hz), (half, t / 2, hz))]
        geoms = "".join(
            f'<geom name="{name}_part{i}" type="box" pos="{_v(p)}" size="{_v(s)}" rgba="{_v(rgba)}" '
            f'mass="{mass / 6:.4f}" friction="1.2 0.01 0.001" condim="4"/>'
            for i, (p, s) in enumerate(parts)
        )
        knob = (f'<geom name="{name}_knob" type="box" pos="0 0 {height + knob_half}" '
                f'size="{knob_half} {knob_half} {knob_half}" rgba="0.15 0.15 0.15 1" mass="{mass / 6:.4f}" '
                f'friction="1.5 0.01 0.001" condim="4"/>')
        self.bodies.append(f'<body name="{name}" pos="{_v(pos)}"><freejoint name="{name}_joint"/>{geoms}{knob}</body>')
        self.bodies.append(f'<body name="{name}_lowerer" mocap="true" pos="{_v(pos)}"/>')
        self.equalities.append(f'<weld name="{name}_hold" body1="{name}_lowerer" body2="{name}" solref="0.02 1"/>')

    def add_button(self, name: str, pos, rgba, half=0.03) -> None:
        """A spring-loaded push button: a cap on a vertical slide joint above a fixed housing.

        The housing belongs to the world, whose contacts MuJoCo never filters, so the cap floats
        its travel above it and stops on the joint limit instead; gravity compensation keeps the
        cap's weight from sagging the spring. The cap body rests at BUTTON_CAP_Z above `pos`.
        """
        self.bodies.append(
            f'<body name="{name}_base" pos="{_v(pos)}">'
            f'<geom name="{name}_housing" type="box" size="{half + 0.008} {half + 0.008} 0.01" pos="0 0 0.01" '
            f'rgba="0.3 0.3 0.32 1"/><body name="{name}" pos="0 0 {BUTTON_CAP_Z}" gravcomp="1">'
            f'<joint name="{name}_joint" type="slide" axis="0 0 1" range="-{BUTTON_TRAVEL} 0" stiffness="40" damping="2" '
            f'springref="0"/><geom name="{name}" type="box" size="{half} {half} {BUTTON_CAP_HALF}" '
            f'pos="0 0 {BUTTON_CAP_HALF}" rgba="{_v(rgba)}" mass="0.02"/></body></body>'
        )

    def add_chute(self, name: str, xy, half: float, rgba=(0.12, 0.12, 0.14, 1)) -> None:
        """A square hole in the table top at `xy` over a chute that slides what falls in under the
        table towards the front (-y), where the table top hides it from every camera above it.

        Storing is a drop: no walls to clear, so a release 3 cm off still lands inside, and nothing
        stored can be seen (or counted by looking) afterwards. The ramp's low friction (its
        priority makes it win over the objects' own) lets a block slide at 25 degrees."""
        if self.table_hole is not None:
            raise ValueError("a scene has at most one chute")
        self.table_hole = (float(xy[0]), float(xy[1]), float(half))
        x, y = xy
        drop, length = 0.15, 2 * half + CHUTE_RUN
        angle = float(np.arctan2(drop, length))
        y_mid, z_mid = y + half - length / 2, -0.06 - drop / 2
        w = 0.005
        geoms = [
            f'<geom name="{name}_ramp" type="box" pos="{_v((x, y_mid, z_mid))}" euler="{angle:.5f} 0 0" '
            f'size="{half} {length / 2 / np.cos(angle):.5f} {w}" rgba="{_v(rgba)}" friction="0.05 0.01 0.001" '
            f'priority="1"/>',
        ]
        for i, sx in enumerate((-1, 1)):  # side walls, the hole's back wall and the front stop
            geoms.append(f'<geom name="{name}_wall{i}" type="box" pos="{_v((x + sx * (half + w), y_mid, -0.15))}" '
                         f'size="{w} {length / 2 + w} 0.11" rgba="{_v(rgba)}"/>')
        geoms.append(f'<geom name="{name}_wall2" type="box" pos="{_v((x, y + half + w, -0.15))}" '
                     f'size="{half} {w} 0.11" rgba="{_v(rgba)}"/>')
        geoms.append(f'<geom name="{name}_wall3" type="box" pos="{_v((x, y + half - length - w, -0.15))}" '
                     f'size="{half} {w} 0.11" rgba="{_v(rgba)}"/>')
        self.bodies.append(f'<body name="{name}">{"".join(geoms)}</body>')

    def add_gripper(self, prefix: str, home, cameras: bool) -> None:
        """A second gripper (a scripted partner), same mechanics as the robot's."""
        self.extra_grippers.append(_gripper_xml(prefix, home, cameras=cameras, image_size=self.image_size))
        self.actuators.append(_gripper_actuators(prefix))

    # --- output ------------------------------------------------------------------------------
    def to_xml(self) -> str:
        front = (0.0, -0.62, 0.46)
        front_axes = look_at_xyaxes(front, (0.0, 0.0, 0.0))
        return f"""
<mujoco model="halo_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{max(self.image_size, 256)}" offheight="{max(self.image_size, 256)}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.05" pos="0 0 -0.75" rgba="0.25 0.25 0.27 1"/>
    {self._table_xml()}
    <camera name="agentview" pos="{_v(front)}" xyaxes="{front_axes}" fovy="52"/>
    {_gripper_xml("hand", HOME, True, self.image_size, self.finger_open, self.finger_half_width)}
    {"".join(self.extra_grippers)}
    {"".join(self.bodies)}
  </worldbody>
  <equality>{"".join(self.equalities)}</equality>
  <actuator>{_gripper_actuators("hand", self.finger_open)}{"".join(self.actuators)}</actuator>
</mujoco>"""


    def _table_xml(self) -> str:
        """The table top: one box, or four around the chute's hole."""
        hx, hy, hz = TABLE_HALF
        style = 'rgba="0.62 0.52 0.40 1" friction="1 0.01 0.001"'
        if self.table_hole is None:
            return f'<geom name="table" type="box" size="{hx} {hy} {hz}" pos="0 0 {-hz}" {style}/>'
        x, y, h = self.table_hole
        parts = [  # (x0, x1, y0, y1): left and right of the hole full depth, then in front and behind it
            (-hx, x - h, -hy, hy), (x + h, hx, -hy, hy), (x - h, x + h, -hy, y - h), (x - h, x + h, y + h, hy)]
        return "".join(
            f'<geom name="table{"" if i == 0 else i}" type="box" size="{_v(((x1 - x0) / 2, (y1 - y0) / 2, hz))}" '
            f'pos="{_v(((x0 + x1) / 2, (y0 + y1) / 2, -hz))}" {style}/>'
            for i, (x0, x1, y0, y1) in enumerate(parts))


def _gripper_xml(prefix: str, home, cameras: bool, image_size: int, finger_open: float = FINGER_OPEN,
                 finger_half_width: float = FINGER_HALF_WIDTH) -> str:
    # behind the palm (the fingers are 7 cm wide), looking down and ahead past them
    cam = (f'<camera name="wrist" pos="0 -0.08 0.0" xyaxes="1 0 0 0 0.94 0.34" fovy="75"/>' if cameras else "")
    return f"""
    <body name="{prefix}_mount" pos="{_v(home)}">
      <joint name="{prefix}_x" type="slide" axis="1 0 0" range="-0.4 0.4" damping="5"/>
      <joint name="{prefix}_y" type="slide" axis="0 1 0" range="-0.6 0.6" damping="5"/>
      <joint name="{prefix}_z" type="slide" axis="0 0 1" range="-0.3 0.2" damping="5"/>
      <body name="{prefix}" gravcomp="1">
        <geom name="{prefix}_palm" type="box" size="0.05 0.02 0.012" rgba="0.2 0.2 0.22 1" mass="0.5"/>
        {cam}
        <body name="{prefix}_finger_left" pos="0 0 -0.012" gravcomp="1">
          <joint name="{prefix}_finger_left" type="slide" axis="1 0 0" range="-{finger_open} 0" damping="2"/>
          <geom name="{prefix}_finger_left" type="box" pos="0 0 -0.035" size="0.006 {finger_half_width} 0.035" rgba="0.85 0.85 0.88 1"
                mass="0.05" friction="1.5 0.01 0.001" condim="4"/>
        </body>
        <body name="{prefix}_finger_right" pos="0 0 -0.012" gravcomp="1">
          <joint name="{prefix}_finger_right" type="slide" axis="-1 0 0" range="-{finger_open} 0" damping="2"/>
          <geom name="{prefix}_finger_right" type="box" pos="0 0 -0.035" size="0.006 {finger_half_width} 0.035" rgba="0.85 0.85 0.88 1"
                mass="0.05" friction="1.5 0.01 0.001" condim="4"/>
        </body>
      </body>
    </body>"""


def _gripper_actuators(prefix: str, finger_open: float = FINGER_OPEN) -> str:
    arm = "".join(
        f'<position name="{prefix}_{a}" joint="{prefix}_{a}" kp="1000" kv="60" forcerange="-60 60"/>' for a in "xyz"
    )
    fingers = "".join(
        f'<position name="{prefix}_finger_{s}" joint="{prefix}_finger_{s}" kp="300" forcerange="-12 12" '
        f'ctrlrange="-{finger_open} 0"/>'
        for s in ("left", "right")
    )
    return arm + fingers
