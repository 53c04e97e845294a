"""``SceneSpec -> Scene``: compile one MJCF per task (fixed capacities) plus index tables.

One compiled model serves every episode of a task: object slots are fixed by the spec,
poses (qpos / mocap) and colours (rgba arrays) vary per world, unused slots are parked.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from envs.scene import franka, objects

TIMESTEP = 0.005  # s; 10 substeps per 20 Hz control step
CONTROL_DT = 0.05
SOLVER_ITERATIONS, LS_ITERATIONS = 4, 8
FRONT_EYE, FRONT_TARGET, FRONT_FOVY = (0.3, 0.0, 0.4), (0.0, 0.0, -0.2), 90.0
CAMERA_RES = (256, 256)
# Parking lot for unused slots: on the table plane, behind the front camera (which looks
# towards -x) and 1.8 m beyond the arm's reach, in a grid with 0.35 m spacing.
PARK_X0, PARK_Y0, PARK_SPACING, PARK_COLS = 2.0, -2.0, 0.35, 12
MAX_OBJECTS = 32  # sanity bound on the total slot count
# MJX only (C MuJoCo ignores the numeric): per collision-function group (box-box, capsule-box,
# ...; planes excepted), run the narrow phase on the K geom pairs whose bounding spheres overlap
# most, not on every candidate pair. MJX has static shapes, so without it every candidate pair
# emits its contact rows each substep whether or not the geoms touch (ButtonUnmask's containers
# make 4,336 box-box pairs, 17,344 contacts). A touching pair always has overlapping bounding
# spheres, so it is dropped only when more than K pairs of its group overlap more than it does;
# the default leaves a wide margin for the task scenes (a covered cube and its container's walls
# are ~6 such pairs). tests/test_physics.py checks a scene at the bound against C MuJoCo.
MJX_MAX_GEOM_PAIRS = 64


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """Object capacities (slots per kind) and the tool held by the robot."""
    cube: int = 0
    container: int = 0
    button: int = 0
    target: int = 0
    bin: int = 0
    peg: int = 0
    box_hole: int = 0
    stick: int = 0
    tool: str = "gripper"  # "gripper" | "stick"
    # Free objects (cube, container, peg) collide with each other. Turn off for tasks that
    # never stack, pile or push objects into one another: it is MJX's most expensive contact set.
    object_contacts: bool = True
    # MJX narrow-phase pair budget per collision group (see MJX_MAX_GEOM_PAIRS); -1 = every pair.
    max_geom_pairs: int = MJX_MAX_GEOM_PAIRS
    # MJX contact-point cap per condim group (MJX's max_contact_points numeric; -1 = off, C
    # MuJoCo ignores it): after the narrow phase only the K contacts with the smallest distance
    # become constraint rows. Every row costs solver work each substep whether or not it is
    # active; an active contact (dist < margin) is dropped only when more than K are active at
    # once, which ``envs.physics.mjx_backend.active_contacts`` counts.
    max_contact_points: int = -1

    def validate(self) -> "SceneSpec":
        for kind in objects.KINDS:
            n = getattr(self, kind)
            if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 0:
                raise ValueError(f"SceneSpec.{kind}: capacity must be an int >= 0, got {n!r}")
        if not isinstance(self.object_contacts, bool):
            raise ValueError(f"SceneSpec.object_contacts: must be a bool, got {self.object_contacts!r}")
        if (not isinstance(self.max_geom_pairs, (int, np.integer)) or isinstance(self.max_geom_pairs, bool)
                or (self.max_geom_pairs < 1 and self.max_geom_pairs != -1)):
            raise ValueError(f"SceneSpec.max_geom_pairs: must be an int >= 1 or -1 (every pair), "
                             f"got {self.max_geom_pairs!r}")
        if (not isinstance(self.max_contact_points, (int, np.integer)) or isinstance(self.max_contact_points, bool)
                or (self.max_contact_points < 1 and self.max_contact_points != -1)):
            raise ValueError(f"SceneSpec.max_contact_points: must be an int >= 1 or -1 (off), "
                             f"got {self.max_contact_points!r}")
        if self.tool not in ("gripper", "stick"):
            raise ValueError(f"SceneSpec.tool: unknown tool {self.tool!r} (valid: gripper, stick)")
        total = sum(getattr(self, k) for k in objects.KINDS)
        if total > MAX_OBJECTS:
            raise ValueError(f"SceneSpec: {total} object slots exceed MAX_OBJECTS={MAX_OBJECTS}")
        return self

    @property
    def kinds(self) -> tuple[str, ...]:
        """Kind of each object slot, in slot order (kinds in ``objects.KINDS`` order)."""
        return tuple(k for k in objects.KINDS for _ in range(getattr(self, k)))


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Compiled model + static index tables (numpy; never traced)."""
    spec: SceneSpec
    xml: str
    mj_model: mujoco.MjModel
    entity_names: tuple[str, ...]     # index = segmentation id; 0 = background/table
    geom_entity: np.ndarray           # int32[ngeom]
    geom_visible: np.ndarray          # bool[ngeom]: drawn by the renderer (group < 3)
    geom_rgba: np.ndarray             # float32[ngeom, 4] default colours
    robot_entities: np.ndarray        # int32[L] entity ids of robot links (1..L)
    obj_kind: tuple[str, ...]         # [nobj]
    obj_entity: np.ndarray            # int32[nobj]
    obj_body: np.ndarray              # int32[nobj]
    obj_qpos_adr: np.ndarray          # int32[nobj] free-joint qpos address, -1 for mocap objects
    obj_dof_adr: np.ndarray           # int32[nobj] free-joint dof address, -1 for mocap objects
    obj_mocap_id: np.ndarray          # int32[nobj] mocap index (button: its anchor), -1 for free objects
    obj_rest_z: np.ndarray            # float32[nobj] origin height when resting on the table
    obj_geoms: tuple[np.ndarray, ...]  # geom ids per slot
    park_pos: np.ndarray              # float32[nobj, 3] parked pose of unused slots (quat = identity)
    arm_qpos_adr: np.ndarray          # int32[7]
    arm_dof_adr: np.ndarray           # int32[7]
    arm_range: np.ndarray             # float32[7, 2]
    home_q: np.ndarray                # float32[7]
    finger_qpos_adr: np.ndarray       # int32[2] (left, right); empty for the stick tool
    finger_geoms: tuple[np.ndarray, np.ndarray]  # collision geoms of (left, right) finger
    button_qpos_adr: np.ndarray       # int32[nbutton] press-slide qpos (depth, m, >= 0)
    button_obj: np.ndarray            # int32[nbutton] object slot of each button
    hand_body: int
    tcp_site: int
    tcp_in_hand: np.ndarray           # float32[3] site offset in the hand frame
    cam_front: int
    cam_wrist: int
    table_geom: int

    @property
    def nobj(self) -> int:
        return len(self.obj_kind)

    @property
    def has_gripper(self) -> bool:
        return self.spec.tool == "gripper"

    def slots(self, kind: str) -> np.ndarray:
        """Object slot indices of ``kind`` (in slot order)."""
        if kind not in objects.KINDS:
            raise ValueError(f"kind: unknown object kind {kind!r} (valid: {', '.join(objects.KINDS)})")
        return np.array([i for i, k in enumerate(self.obj_kind) if k == kind], np.int32)


def _look_at_xyaxes(eye, target, up=(0.0, 0.0, 1.0)) -> str:
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    x /= np.linalg.norm(x)
    y = np.cross(-fwd, x)
    return " ".join(f"{v:.6f}" for v in (*x, *y))


def park_positions(kinds) -> np.ndarray:
    out = np.zeros((len(kinds), 3), np.float32)
    for i, k in enumerate(kinds):
        out[i] = (PARK_X0 + PARK_SPACING * (i // PARK_COLS), PARK_Y0 + PARK_SPACING * (i % PARK_COLS),
                  objects.REST_Z[k])
    return out


def scene_xml(spec: SceneSpec) -> str:
    kinds = spec.kinds
    park = park_positions(kinds)
    bodies = "\n".join(objects.object_xml(i, k, park[i], spec.object_contacts) for i, k in enumerate(kinds))
    tendon, equality, actuators = franka.robot_extras_xml(spec.tool)
    equality += "".join(objects.button_weld_xml(i) for i, k in enumerate(kinds) if k == "button")
    w, h = CAMERA_RES
    numerics = [(name, v) for name, v in (("max_geom_pairs", spec.max_geom_pairs),
                                          ("max_contact_points", spec.max_contact_points)) if v > 0]
    custom = ("<custom>" + "".join(f'<numeric name="{name}" data="{int(v)}"/>' for name, v in numerics)
              + "</custom>") if numerics else ""
    return f"""<mujoco model="ledger_franka">
  {custom}
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" iterations="{SOLVER_ITERATIONS}" ls_iterations="{LS_ITERATIONS}"
          integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual><global offwidth="{w}" offheight="{h}"/></visual>
  <worldbody>
    <light name="top" pos="0 0 2" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="0 0 0.05" rgba="0.8 0.75 0.65 1" contype="1" conaffinity="0"
          condim="3" friction="1 0.005 0.0001"/>
    <camera name="front" pos="{' '.join(map(str, FRONT_EYE))}" xyaxes="{_look_at_xyaxes(FRONT_EYE, FRONT_TARGET)}"
            fovy="{FRONT_FOVY}" resolution="{w} {h}"/>
    {franka.robot_xml(spec.tool)}
    {bodies}
  </worldbody>
  <tendon>{tendon}</tendon>
  <equality>{equality}</equality>
  <actuator>{actuators}</actuator>
</mujoco>"""


ROBOT_BODIES = ("link0", "link1", "link2", "link3", "link4", "link5", "link6", "link7", "hand",
                "left_finger", "right_finger")


def build_scene(spec: SceneSpec) -> Scene:
    """Compile the MJCF of ``spec`` and the index tables other parts use."""
    if not isinstance(spec, SceneSpec):
        raise TypeError(f"spec: expected SceneSpec, got {type(spec).__name__}")
    spec.validate()
    xml = scene_xml(spec)
    m = mujoco.MjModel.from_xml_string(xml)
    bid = lambda s: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, s)  # noqa: E731
    jid = lambda s: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, s)  # noqa: E731
    gid = lambda s: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, s)  # noqa: E731

    robot = [b for b in ROBOT_BODIES if bid(b) >= 0]
    kinds = spec.kinds
    entity_names = ("background",) + tuple(robot) + tuple(f"obj{i}:{k}" for i, k in enumerate(kinds))
    body_entity = np.zeros(m.nbody, np.int32)
    for e, b in enumerate(robot, start=1):
        body_entity[bid(b)] = e
    obj_body = np.array([bid(f"obj{i}") for i in range(len(kinds))], np.int32)
    obj_entity = np.arange(len(kinds), dtype=np.int32) + 1 + len(robot)
    for i, b in enumerate(obj_body):
        body_entity[b] = obj_entity[i]
        if bid(f"obj{i}_anchor") >= 0:
            body_entity[bid(f"obj{i}_anchor")] = obj_entity[i]
        for c in range(m.nbody):  # children (button cap) belong to the same object
            if m.body_parentid[c] == b and c != b:
                body_entity[c] = obj_entity[i]
    geom_entity = body_entity[m.geom_bodyid].astype(np.int32)

    obj_qpos, obj_dof, obj_mocap, obj_geoms = [], [], [], []
    for i, k in enumerate(kinds):
        j = jid(f"obj{i}_free")
        obj_qpos.append(m.jnt_qposadr[j] if j >= 0 else -1)
        obj_dof.append(m.jnt_dofadr[j] if j >= 0 else -1)
        anchor = bid(f"obj{i}_anchor")
        obj_mocap.append(m.body_mocapid[anchor if anchor >= 0 else obj_body[i]])
        obj_geoms.append(np.nonzero(geom_entity == obj_entity[i])[0].astype(np.int32))
    arm_j = [jid(f"joint{i}") for i in range(1, 8)]
    fingers = [jid("left_finger_joint"), jid("right_finger_joint")] if spec.tool == "gripper" else []
    buttons = [i for i, k in enumerate(kinds) if k == "button"]
    hand = bid("hand")
    tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    finger_geoms = ((np.array([gid("left_finger_pad")], np.int32), np.array([gid("right_finger_pad")], np.int32))
                    if fingers else (np.zeros(0, np.int32), np.zeros(0, np.int32)))
    return Scene(
        spec=spec, xml=xml, mj_model=m, entity_names=entity_names,
        geom_entity=geom_entity, geom_visible=(m.geom_group < 3),
        geom_rgba=np.array(m.geom_rgba, np.float32), robot_entities=np.arange(1, len(robot) + 1, dtype=np.int32),
        obj_kind=kinds, obj_entity=obj_entity, obj_body=obj_body,
        obj_qpos_adr=np.array(obj_qpos, np.int32), obj_dof_adr=np.array(obj_dof, np.int32),
        obj_mocap_id=np.array(obj_mocap, np.int32),
        obj_rest_z=np.array([objects.REST_Z[k] for k in kinds], np.float32), obj_geoms=tuple(obj_geoms),
        park_pos=park_positions(kinds),
        arm_qpos_adr=m.jnt_qposadr[arm_j].astype(np.int32), arm_dof_adr=m.jnt_dofadr[arm_j].astype(np.int32),
        arm_range=m.jnt_range[arm_j].astype(np.float32), home_q=np.array(franka.HOME_Q, np.float32),
        finger_qpos_adr=np.array([m.jnt_qposadr[j] for j in fingers], np.int32), finger_geoms=finger_geoms,
        button_qpos_adr=np.array([m.jnt_qposadr[jid(f"obj{i}_press")] for i in buttons], np.int32),
        button_obj=np.array(buttons, np.int32), hand_body=hand, tcp_site=tcp,
        tcp_in_hand=np.array(m.site_pos[tcp], np.float32),
        cam_front=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "front"),
        cam_wrist=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist"),
        table_geom=gid("table"),
    )
