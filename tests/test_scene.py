"""Scene builder: model facts, index tables, object library behaviour (C MuJoCo only; fast)."""
import mujoco
import numpy as np
import pytest

from envs.scene import KINDS, SceneSpec, build_scene, default_ctrl, default_state, place_objects
from envs.scene import franka

ALL = SceneSpec(cube=3, container=2, button=2, target=2, bin=1, peg=2, box_hole=1, stick=2)


@pytest.fixture(scope="module")
def scene():
    return build_scene(ALL)


def _data(scene, pos=None, active=None):
    m = scene.mj_model
    q, mp, mq = default_state(scene)
    if pos is not None:
        quat = np.tile([1.0, 0, 0, 0], (scene.nobj, 1))
        q, mp, mq = (np.asarray(a) for a in place_objects(scene, q, mp, mq, pos, quat, active))
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = q, mp, mq
    d.ctrl[:] = default_ctrl(scene)
    mujoco.mj_forward(m, d)
    return d


def test_slots_and_entities(scene):
    assert scene.obj_kind == ALL.kinds and scene.nobj == 15
    assert list(scene.slots("cube")) == [0, 1, 2] and list(scene.slots("stick")) == [13, 14]
    assert scene.entity_names[0] == "background" and scene.entity_names[1] == "link0"
    assert scene.entity_names[int(scene.obj_entity[5])] == "obj5:button"
    m = scene.mj_model
    # every geom of an object body (button cap included) maps to that object's entity
    for i in range(scene.nobj):
        assert len(scene.obj_geoms[i]) >= 1
        assert np.all(scene.geom_entity[scene.obj_geoms[i]] == scene.obj_entity[i])
    assert scene.geom_entity[scene.table_geom] == 0
    assert len(scene.obj_geoms[int(scene.slots("container")[0])]) == 6  # 4 walls, top, knob
    peg = scene.obj_geoms[int(scene.slots("peg")[0])]
    assert len(peg) == 2 and not np.allclose(m.geom_rgba[peg[0]], m.geom_rgba[peg[1]])
    free = [i for i, k in enumerate(scene.obj_kind) if k in ("cube", "container", "peg", "button")]
    assert np.all(scene.obj_qpos_adr[free] >= 0)
    assert np.all(scene.obj_mocap_id[[i for i, k in enumerate(scene.obj_kind) if k not in
                                      ("cube", "container", "peg")]] >= 0)
    assert m.ngeom == len(scene.geom_visible) and not scene.geom_visible[
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "obj5_cap_col")]


def test_robot_matches_panda_xml(scene):
    m = scene.mj_model
    np.testing.assert_allclose(scene.arm_range, np.array(franka.ARM_RANGE), atol=1e-6)
    assert np.allclose(m.actuator_gainprm[:7, 0], franka.ARM_KP)
    assert np.allclose(-m.actuator_biasprm[:7, 2], franka.ARM_KV)
    assert np.allclose(m.actuator_forcerange[:7, 1], franka.ARM_FORCE)
    assert np.allclose(m.dof_armature[scene.arm_dof_adr], 0.1) and np.allclose(m.dof_damping[scene.arm_dof_adr], 1.0)
    link0 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "link0")
    assert np.allclose(m.body_pos[link0], (-0.615, 0, 0))
    fingers = [m.jnt_qposadr.tolist().index(a) for a in scene.finger_qpos_adr]
    assert np.allclose(m.jnt_range[fingers], [[0, 0.04]] * 2)
    d = _data(scene)
    # home: tool points straight down, 0.1034 m below the flange
    tcp = d.site_xmat[scene.tcp_site].reshape(3, 3)
    np.testing.assert_allclose(tcp[:, 2], (0, 0, -1), atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(d.site_xpos[scene.tcp_site] - d.xpos[scene.hand_body]), 0.1034, atol=1e-6)


def test_front_camera(scene):
    d = _data(scene)
    eye, target = np.array([0.3, 0, 0.4]), np.array([0.0, 0, -0.2])
    np.testing.assert_allclose(d.cam_xpos[scene.cam_front], eye, atol=1e-9)
    fwd = -d.cam_xmat[scene.cam_front].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(fwd, (target - eye) / np.linalg.norm(target - eye), atol=1e-6)
    m = scene.mj_model
    assert m.cam_fovy[scene.cam_front] == 90 and tuple(m.cam_resolution[scene.cam_front]) == (256, 256)
    assert m.cam_bodyid[scene.cam_wrist] == scene.hand_body


def test_parked_slots_out_of_view_and_apart(scene):
    d = _data(scene)
    m = scene.mj_model
    cam_p, cam_r = d.cam_xpos[scene.cam_front], d.cam_xmat[scene.cam_front].reshape(3, 3)
    for i in range(scene.nobj):
        for g in scene.obj_geoms[i]:
            local = cam_r.T @ (d.geom_xpos[g] - cam_p)
            assert local[2] > 0, f"slot {i} geom {g} is in front of the front camera"  # behind it
        assert d.xpos[scene.obj_body[i]][0] >= 1.9 and abs(d.xpos[scene.obj_body[i]][2] - scene.obj_rest_z[i]) < 0.02
    xy = scene.park_pos[:, :2]
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(scene.nobj)
    assert dist.min() >= 0.3
    # parked objects stay put
    for _ in range(100):
        mujoco.mj_step(m, d)
    for i in range(scene.nobj):
        assert np.linalg.norm(d.xpos[scene.obj_body[i]] - scene.park_pos[i]) < 0.01


def test_place_objects_matches_reference(scene):
    rng = np.random.default_rng(0)
    pos = rng.uniform(-0.3, 0.3, (scene.nobj, 3)).astype(np.float32)
    active = rng.uniform(size=scene.nobj) < 0.5
    quat = np.tile([1.0, 0, 0, 0], (scene.nobj, 1)).astype(np.float32)
    q0, mp0, mq0 = default_state(scene)
    q, mp, mq = (np.asarray(a) for a in place_objects(scene, q0, mp0, mq0, pos, quat, active))
    for i in range(scene.nobj):
        want = pos[i] if active[i] else scene.park_pos[i]
        if scene.obj_qpos_adr[i] >= 0:
            np.testing.assert_allclose(q[scene.obj_qpos_adr[i]:scene.obj_qpos_adr[i] + 3], want)
        if scene.obj_mocap_id[i] >= 0:
            np.testing.assert_allclose(mp[scene.obj_mocap_id[i]], want)
    np.testing.assert_array_equal(q[scene.arm_qpos_adr], scene.home_q)
    with pytest.raises(ValueError, match="pos"):
        place_objects(scene, q0, mp0, mq0, pos[:-1], quat, active)


def test_bad_spec_names_field():
    with pytest.raises(ValueError, match=r"SceneSpec\.cube"):
        build_scene(SceneSpec(cube=-1))
    with pytest.raises(ValueError, match=r"SceneSpec\.tool"):
        build_scene(SceneSpec(tool="hammer"))
    with pytest.raises(ValueError, match="MAX_OBJECTS"):
        build_scene(SceneSpec(cube=40))
    with pytest.raises(ValueError, match="kind"):
        build_scene(SceneSpec(cube=1)).slots("cubes")
    assert set(KINDS) == {"cube", "container", "button", "target", "bin", "peg", "box_hole", "stick"}


def test_stick_variant():
    s = build_scene(SceneSpec(stick=1, tool="stick"))
    m = s.mj_model
    assert not s.has_gripper and m.nu == 7 and len(s.finger_qpos_adr) == 0
    assert "left_finger" not in s.entity_names
    np.testing.assert_allclose(s.tcp_in_hand, (0, 0, franka.STICK_TIP_IN_HAND))


def test_container_covers_cube_and_button_spring():
    s = build_scene(SceneSpec(cube=1, container=1, button=1))
    pos = np.array([[0.0, 0.0, 0.02], [0.0, 0.0, 0.01], [0.0, -0.2, 0.0]], np.float32)
    d = _data(s, pos, np.ones(3, bool))
    m = s.mj_model
    for _ in range(200):
        mujoco.mj_step(m, d)
    cube, cont = d.xpos[s.obj_body[0]], d.xpos[s.obj_body[1]]
    # the container rests on the table around the cube, not on top of it
    assert abs(cont[2]) < 3e-3 and np.linalg.norm(cube[:2] - cont[:2]) < 0.02 and abs(cube[2] - 0.02) < 2e-3
    # press the cap with 2.4 N: depth = 2.4 / 300 m, the base stays at its anchor; release: back to 0
    cap = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "obj2_cap")
    d.xfrc_applied[cap, 2] = -2.4
    for _ in range(200):
        mujoco.mj_step(m, d)
    depth = d.qpos[s.button_qpos_adr[0]]
    np.testing.assert_allclose(depth, 2.4 / 300.0, rtol=0.05)
    assert np.linalg.norm(d.xpos[s.obj_body[2]] - (0, -0.2, 0)) < 2e-3
    d.xfrc_applied[:] = 0
    for _ in range(200):
        mujoco.mj_step(m, d)
    assert abs(d.qpos[s.button_qpos_adr[0]]) < 1e-3


@pytest.mark.parametrize("object_contacts", [True, False])
def test_object_contacts_switch(object_contacts):
    """Stacked cube rests on the lower one only when free objects collide with each other."""
    s = build_scene(SceneSpec(cube=2, bin=1, object_contacts=object_contacts))
    pos = np.array([[0.0, 0.0, 0.02], [0.0, 0.0, 0.065], [0.0, 0.3, 0.0]], np.float32)
    d = _data(s, pos, np.ones(3, bool))
    for _ in range(200):
        mujoco.mj_step(s.mj_model, d)
    top = d.xpos[s.obj_body[1]][2]
    if object_contacts:
        assert abs(top - 0.06) < 3e-3
    else:
        assert abs(top - 0.02) < 3e-3  # fell through onto the table
    assert s.mj_model.geom_conaffinity[s.obj_geoms[2][0]] & 4  # the bin still takes cubes
