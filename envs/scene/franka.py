"""Franka Emika Panda MJCF fragment built from primitives.

Kinematic chain, joint axes/limits, armature, damping, actuator gains (kp/kv) and force
ranges are the published values of MuJoCo Menagerie's ``franka_emika_panda/panda.xml``;
the meshes are replaced by capsules (arm links, visual only) and boxes (fingers), because
the JAX renderer and MJX both work best on primitives.  Differences from panda.xml, and why:

* ``link8`` is merged into ``link7`` (the hand sits at z = 0.107 in link7, as in mjx_panda.xml).
* Arm bodies use ``gravcomp="1"``: the real Franka controller compensates gravity; without
  it the kp of panda.xml leaves ~1 cm of sag at the tool, which the IK cannot see.
* Gripper actuator: panda.xml's tendon actuator on the ``split`` tendon (force +-100 N) with
  ctrl in metres of tendon length 0..0.04 instead of 0..255, but kp 1000 N/m, kv 30 instead
  of 100 / 10: panda.xml's gain squeezes a 4 cm cube with only 1.85 N (the real hand holds
  70 N), and a carried cube slipped out; with 1000 it is ~18 N.
* Finger collision is one box per finger whose inner face matches the pad of panda.xml
  (1.5 mm from the centre line at q = 0), with friction 1.5 for holding a 4 cm cube.

Contact bits (contype / conaffinity), shared with ``objects.py``:
  table 1/0, robot 2/1, free objects 4/7, fixed objects 8/6, button caps 8/2.
So: robot-table, robot-object, object-object, object-table, fixed-robot, fixed-object.
Arm links never collide (visual only): tasks keep the arm above the table.
"""

# Joint limits (rad) and actuator gains of panda.xml.
ARM_RANGE = (
    (-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
    (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973),
)
ARM_KP = (4500.0, 4500.0, 3500.0, 3500.0, 2000.0, 2000.0, 2000.0)
ARM_KV = (450.0, 450.0, 350.0, 350.0, 200.0, 200.0, 200.0)
ARM_FORCE = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
ARMATURE = 0.1
DAMPING = 1.0
# Menagerie "home" keyframe: gripper pointing down, fingers along world y.
HOME_Q = (0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853)
FINGER_MAX = 0.04  # m per finger
GRIPPER_KP, GRIPPER_KV, GRIPPER_FORCE = 1000.0, 30.0, 100.0

# Tool-centre point in the hand frame (Franka's flange-to-TCP offset is 0.1034 m).
TCP_IN_HAND = 0.1034
# Stick-tool variant: capsule along the hand z axis; the tip site is its end.
STICK_RADIUS, STICK_FROM, STICK_TO = 0.01, 0.05, 0.20
STICK_TIP_IN_HAND = STICK_TO + STICK_RADIUS

WHITE = "0.92 0.92 0.93 1"
DARK = "0.25 0.25 0.25 1"

_ROBOT_COL = 'contype="2" conaffinity="1" condim="3" friction="1.5 0.005 0.0001" solref="0.01 1" solimp="0.99 0.995 0.001"'
_VIS = 'contype="0" conaffinity="0"'


def _cap(fromto, r, rgba=WHITE):
    return f'<geom type="capsule" fromto="{fromto}" size="{r}" rgba="{rgba}" {_VIS}/>'


def _finger(name: str, quat: str) -> str:
    return f"""
        <body name="{name}" pos="0 0 0.0584" quat="{quat}">
          <inertial mass="0.015" pos="0 0 0" diaginertia="2.375e-6 2.375e-6 7.5e-7"/>
          <joint name="{name}_joint" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" armature="{ARMATURE}" damping="{DAMPING}"/>
          <geom name="{name}_pad" type="box" size="0.0095 0.006 0.026" pos="0 0.0075 0.028" rgba="{DARK}" {_ROBOT_COL}/>
        </body>"""


def robot_xml(tool: str = "gripper") -> str:
    """``<body>`` tree of the Panda; ``tool`` is ``"gripper"`` or ``"stick"``."""
    if tool == "gripper":
        hand_tool = _finger("left_finger", "1 0 0 0") + _finger("right_finger", "0 0 0 1")
        tcp = TCP_IN_HAND
    elif tool == "stick":
        hand_tool = (f'<geom name="stick_tool" type="capsule" fromto="0 0 {STICK_FROM} 0 0 {STICK_TO}" '
                     f'size="{STICK_RADIUS}" rgba="0.55 0.35 0.2 1" {_ROBOT_COL}/>')
        tcp = STICK_TIP_IN_HAND
    else:
        raise ValueError(f"tool: unknown tool {tool!r} (valid: gripper, stick)")
    j = [f'armature="{ARMATURE}" damping="{DAMPING}" range="{lo} {hi}"' for lo, hi in ARM_RANGE]
    return f"""
  <body name="link0" pos="-0.615 0 0">
    <inertial mass="0.629769" pos="-0.041018 -0.00014 0.049974" fullinertia="0.00315 0.00388 0.004285 8.2904e-7 0.00015 8.2299e-6"/>
    <geom type="cylinder" pos="-0.02 0 0.07" size="0.085 0.07" rgba="{WHITE}" {_VIS}/>
    <body name="link1" pos="0 0 0.333" gravcomp="1">
      <inertial mass="4.970684" pos="0.003875 0.002081 -0.04762" fullinertia="0.70337 0.70661 0.0091170 -0.00013900 0.0067720 0.019169"/>
      <joint name="joint1" axis="0 0 1" {j[0]}/>
      {_cap("0 0 -0.19 0 0 -0.04", 0.065)}
      <body name="link2" quat="1 -1 0 0" gravcomp="1">
        <inertial mass="0.646926" pos="-0.003141 -0.02872 0.003495" fullinertia="0.0079620 2.8110e-2 2.5995e-2 -3.925e-3 1.0254e-2 7.04e-4"/>
        <joint name="joint2" axis="0 0 1" {j[1]}/>
        {_cap("0 0 -0.06 0 0 0.06", 0.065)}
        {_cap("0 0 0 0 -0.2 0", 0.06)}
        <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
          <inertial mass="3.228604" pos="2.7518e-2 3.9252e-2 -6.6502e-2" fullinertia="3.7242e-2 3.6155e-2 1.083e-2 -4.761e-3 -1.1396e-2 -1.2805e-2"/>
          <joint name="joint3" axis="0 0 1" {j[2]}/>
          {_cap("0 0 -0.14 0 0 -0.03", 0.06)}
          {_cap("0 0 0 0.0825 0 0", 0.055)}
          <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
            <inertial mass="3.587895" pos="-5.317e-2 1.04419e-1 2.7454e-2" fullinertia="2.5853e-2 1.9552e-2 2.8323e-2 7.796e-3 -1.332e-3 8.641e-3"/>
            <joint name="joint4" axis="0 0 1" {j[3]}/>
            {_cap("0 0 -0.05 0 0 0.05", 0.058)}
            {_cap("0 0 0 -0.0825 0.13 0", 0.055)}
            <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
              <inertial mass="1.225946" pos="-1.1953e-2 4.1065e-2 -3.8437e-2" fullinertia="3.5549e-2 2.9474e-2 8.627e-3 -2.117e-3 -4.037e-3 2.29e-4"/>
              <joint name="joint5" axis="0 0 1" {j[4]}/>
              {_cap("0 0 -0.25 0 0 -0.03", 0.05)}
              {_cap("0 0.07 -0.18 0 0.07 -0.1", 0.035, DARK)}
              <body name="link6" quat="1 1 0 0" gravcomp="1">
                <inertial mass="1.666555" pos="6.0149e-2 -1.4117e-2 -1.0517e-2" fullinertia="1.964e-3 4.354e-3 5.433e-3 1.09e-4 -1.158e-3 3.41e-4"/>
                <joint name="joint6" axis="0 0 1" {j[5]}/>
                {_cap("0 0 -0.04 0 0 0.03", 0.05)}
                {_cap("0 0 0 0.088 0 0", 0.045)}
                <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                  <inertial mass="7.35522e-01" pos="1.0517e-2 -4.252e-3 6.1597e-2" fullinertia="1.2516e-2 1.0027e-2 4.815e-3 -4.28e-4 -1.196e-3 -7.41e-4"/>
                  <joint name="joint7" axis="0 0 1" {j[6]}/>
                  {_cap("0 0 -0.03 0 0 0.09", 0.045, DARK)}
                  <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                    <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                    <geom name="hand_body" type="capsule" fromto="0 -0.075 0.03 0 0.075 0.03" size="0.025" rgba="{WHITE}" {_ROBOT_COL}/>
                    <site name="tcp" pos="0 0 {tcp}" size="0.005"/>
                    <camera name="wrist" pos="0.05 0 0.04" xyaxes="0 1 0 1 0 0" fovy="90" resolution="256 256"/>
                    {hand_tool}
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>"""


def robot_extras_xml(tool: str = "gripper") -> tuple[str, str, str]:
    """(tendon, equality, actuator) blocks for the robot."""
    acts = "\n".join(
        f'<general name="actuator{i + 1}" joint="joint{i + 1}" gainprm="{kp}" biasprm="0 -{kp} -{kv}" '
        f'biastype="affine" ctrlrange="{lo} {hi}" forcerange="-{f} {f}"/>'
        for i, ((lo, hi), kp, kv, f) in enumerate(zip(ARM_RANGE, ARM_KP, ARM_KV, ARM_FORCE)))
    if tool != "gripper":
        return "", "", acts
    tendon = ('<fixed name="split"><joint joint="left_finger_joint" coef="0.5"/>'
              '<joint joint="right_finger_joint" coef="0.5"/></fixed>')
    equality = ('<joint joint1="left_finger_joint" joint2="right_finger_joint" '
                'solimp="0.95 0.99 0.001" solref="0.005 1"/>')
    acts += (f'\n<general name="gripper" tendon="split" gainprm="{GRIPPER_KP}" '
             f'biasprm="0 -{GRIPPER_KP} -{GRIPPER_KV}" biastype="affine" ctrlrange="0 {FINGER_MAX}" '
             f'forcerange="-{GRIPPER_FORCE} {GRIPPER_FORCE}"/>')
    return tendon, equality, acts
