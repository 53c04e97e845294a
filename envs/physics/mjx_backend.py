"""``mjx`` backend: MJX ``impl="jax"``; batch with ``jax.vmap`` and ``jax.jit`` at the edge (GPU).

One deliberate deviation from ``mjx.step``: the implicitfast velocity derivative. C MuJoCo
(``mjd_actuator_vel``) and MuJoCo Warp drop the kv term of an actuator whose force is clamped
by ``forcerange`` (its force no longer depends on velocity); MJX-JAX 3.17 keeps it, which
over-damps every saturated joint (the Panda's kp saturates at ~20 mrad of error), so a
saturated arm moved at half the speed of the cpu backend. ``_step`` is ``mjx.forward``
followed by MJX's own implicit integration with C's derivative, kept, as C keeps it, in M's
sparsity (an earlier version kept the fingers' coupling through the gripper tendon too, which
C drops: at the test state of test_mjx_implicit_block_solve_equals_the_full_solve a finger's
acceleration was 20 against C's 47).

The implicit solve, (M - dt qDeriv) qacc = qfrc_smooth + qfrc_constraint (C's ``mj_implicit``),
is done per block: M couples no two kinematic trees, and qDeriv is non-zero only on the trees
of damped dofs and of actuated joints and fixed tendons (the arm and gripper here), so only that
block (9 x 9 for the Panda) needs a new factorisation; every other tree (each free object) takes
M^-1 f from the factor ``mjx.forward`` already made. Same maths as one dense nv x nv Cholesky
(81 x 81 with 12 cubes), which stays available as ``MjxBackend(implicit="full")``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.physics import import_mjx

mjx = import_mjx()
from mujoco.mjx._src import forward as mjx_forward  # noqa: E402  (after the quiet import above)
from mujoco.mjx._src import smooth as mjx_smooth  # noqa: E402
from mujoco.mjx._src import support as mjx_support  # noqa: E402

from envs.physics.state import finger_contact_jnp, geom_tables
from envs.scene import Scene


def _qderiv(m, d, dofs=None):
    """d qfrc / d qvel as in C ``mjd_smooth_vel`` for affine actuators (clamped ones skipped);
    ``dofs`` (static index array): only those rows and columns."""
    bias_vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    gain_vel = m.actuator_gainprm[:, 2] * (m.actuator_gaintype == mujoco.mjtGain.mjGAIN_AFFINE)
    vel = bias_vel + gain_vel * d.ctrl
    force = d.actuator_force
    clamped = jnp.asarray(m.actuator_forcelimited) & (
        (force <= m.actuator_forcerange[:, 0]) | (force >= m.actuator_forcerange[:, 1]))
    vel = jnp.where(clamped, 0.0, vel)
    sel = slice(None) if dofs is None else dofs
    moment = d._impl.actuator_moment[:, sel]
    qderiv = moment.T @ (moment * vel[:, None]) - jnp.diag(m.dof_damping[sel])
    if m.ntendon:
        ten_j = d._impl.ten_J[:, sel]
        qderiv -= ten_j.T @ (m.tendon_damping[:, None] * ten_j)
    return qderiv


def implicit_block(mm: mujoco.MjModel):
    """Static layout of the block solve: (dofs, (rows, cols, adr)) where ``dofs`` are the dofs of
    every kinematic tree on which qDeriv can be non-zero (damped dofs, joint and fixed-tendon
    actuators, damped fixed tendons) and (rows, cols, adr) place the sparse M entries of that
    block in a dense [n, n] lower triangle. None when the block is every dof, or when an actuator
    or damped tendon acts through something whose dofs are not known before stepping (a spatial
    tendon, a site or body transmission): then the full solve."""
    trees = set(mm.dof_treeid[mm.dof_damping > 0].tolist())

    def joint_trees(j):
        return set(mm.dof_treeid[mm.dof_jntid == j].tolist())

    def tendon_trees(t):
        adr, num = int(mm.tendon_adr[t]), int(mm.tendon_num[t])
        if np.any(mm.wrap_type[adr:adr + num] != mujoco.mjtWrap.mjWRAP_JOINT):
            return None
        out = set()
        for j in mm.wrap_objid[adr:adr + num]:
            out |= joint_trees(int(j))
        return out

    for t in np.nonzero(mm.tendon_damping > 0)[0]:
        tt = tendon_trees(int(t))
        if tt is None:
            return None
        trees |= tt
    for a in range(mm.nu):
        trn, obj = int(mm.actuator_trntype[a]), int(mm.actuator_trnid[a, 0])
        if trn in (mujoco.mjtTrn.mjTRN_JOINT, mujoco.mjtTrn.mjTRN_JOINTINPARENT):
            tt = joint_trees(obj)
        else:
            tt = tendon_trees(obj) if trn == mujoco.mjtTrn.mjTRN_TENDON else None
        if tt is None:
            return None
        trees |= tt
    dofs = np.nonzero(np.isin(mm.dof_treeid, sorted(trees)))[0].astype(np.int32)
    if len(dofs) == mm.nv:
        return None
    local = np.full(mm.nv, -1)
    local[dofs] = np.arange(len(dofs))
    rows, cols = _m_entries(mm)
    keep = (local[rows] >= 0) & (local[cols] >= 0)
    return dofs, (local[rows[keep]], local[cols[keep]], np.nonzero(keep)[0])


def _m_entries(m):
    """(row, column) of each entry of M's sparse lower triangle, in its storage order (as
    ``mjx_support.full_m`` places them)."""
    return np.repeat(np.arange(m.nv), m.M_rownnz), np.asarray(m.M_colind)


def _m_pattern(m) -> np.ndarray:
    """M's structural non-zeros, bool [nv, nv] (static): C's implicitfast keeps qDeriv only there
    (it factorises M - dt qDeriv in M's sparsity), so e.g. the two fingers' coupling through the
    gripper tendon (siblings: M has no entry between them) is dropped, as C drops it."""
    pat = np.zeros((m.nv, m.nv), bool)
    pat[_m_entries(m)] = True
    return pat | pat.T


def _implicit_qacc(m, d, block=None):
    """The implicitfast acceleration of a forwarded ``d``: (M - dt qDeriv)^-1 (qfrc_smooth +
    qfrc_constraint), with C MuJoCo's actuator-derivative rule and qDeriv in M's sparsity
    (``_m_pattern``); ``block``: ``implicit_block``'s layout (None: one dense nv x nv solve)."""
    f = d.qfrc_smooth + d.qfrc_constraint
    pat = _m_pattern(m)
    if block is None:
        qm = mjx_support.full_m(m, d)   # dense M (M itself when MJX keeps it dense)
        qh, _ = jax.scipy.linalg.cho_factor(qm - m.opt.timestep * jnp.where(pat, _qderiv(m, d), 0.0))
        return jax.scipy.linalg.cho_solve((qh, False), f)
    dofs, (rows, cols, adr) = block
    if mjx_support.is_sparse(m):
        low = jnp.zeros((len(dofs), len(dofs)), d._impl.M.dtype).at[rows, cols].set(d._impl.M[adr])
        qm = low + jnp.tril(low, -1).T
    else:
        qm = d._impl.M[np.ix_(dofs, dofs)]
    qacc = mjx_smooth.solve_m(m, d, f)   # M^-1 f from forward's factor; the block's rows replaced below
    qd = jnp.where(pat[np.ix_(dofs, dofs)], _qderiv(m, d, dofs), 0.0)
    qh, _ = jax.scipy.linalg.cho_factor(qm - m.opt.timestep * qd)
    return qacc.at[dofs].set(jax.scipy.linalg.cho_solve((qh, False), f[dofs]))


def _step(m, d, block=None):
    """``mjx.step`` for implicitfast with C MuJoCo's actuator-derivative rule (``_implicit_qacc``)."""
    d = mjx.forward(m, d)
    return mjx_forward._advance(m, d, d.act_dot, _implicit_qacc(m, d, block))


IMPLICIT = ("blocks", "full")   # the implicit solve per kinematic-tree block, or one dense nv x nv


class MjxBackend:
    """``advance`` for the ``mjx`` backend (single world; vmap/jit outside)."""
    name = "mjx"

    def __init__(self, scene: Scene, implicit: str = "blocks"):
        if implicit not in IMPLICIT:
            raise ValueError(f"implicit: expected one of {', '.join(IMPLICIT)}, got {implicit!r}")
        self.scene = scene
        mm = scene.mj_model
        if mm.opt.integrator != mujoco.mjtIntegrator.mjINT_IMPLICITFAST or np.any(
                mm.actuator_dyntype != mujoco.mjtDyn.mjDYN_NONE) or np.any(mm.dof_dampingpoly):
            raise ValueError("scene: the mjx backend's step assumes implicitfast, actuators without "
                             "dynamics and linear damping")
        self.model = mjx.put_model(mm, impl="jax")
        self._template = mjx.make_data(self.model)
        self.geom_obj, self.geom_side = geom_tables(scene)
        self.implicit = implicit
        self.block = implicit_block(mm) if implicit == "blocks" else None

    def advance(self, nsub, qpos, qvel, warm, ctrl, xfrc, mocap_pos, mocap_quat, time, skip):
        m = self.model
        f = jnp.float32
        d = self._template.replace(
            qpos=jnp.asarray(qpos, f), qvel=jnp.asarray(qvel, f), qacc_warmstart=jnp.asarray(warm, f),
            ctrl=jnp.asarray(ctrl, f), xfrc_applied=jnp.asarray(xfrc, f),
            mocap_pos=jnp.asarray(mocap_pos, f), mocap_quat=jnp.asarray(mocap_quat, f),
            time=jnp.asarray(time, f))
        if nsub:
            stepped = jax.lax.fori_loop(0, nsub, lambda _, dd: _step(m, dd, self.block), d)
            keep = lambda a, b: jnp.where(skip, a, b)  # noqa: E731  (frozen diverged world)
            d = stepped.replace(qpos=keep(d.qpos, stepped.qpos), qvel=keep(d.qvel, stepped.qvel),
                                qacc_warmstart=keep(d.qacc_warmstart, stepped.qacc_warmstart),
                                time=keep(d.time, stepped.time))
            d = mjx.kinematics(m, d)  # contacts stay those of the last substep (as in C)
        else:
            d = mjx.collision(m, mjx.kinematics(m, d))
        c = d._impl.contact
        contact = finger_contact_jnp(self.geom_obj, self.geom_side, self.scene.nobj, c.geom, c.dist)
        return (d.qpos, d.qvel, d.qacc_warmstart, d.time, d.xpos, d.xquat, contact, jnp.zeros((), bool))


def active_contacts(scene: Scene, qpos, mocap_pos, mocap_quat):
    """Active contacts (dist < includemargin) of one world as MJX emits them: ``(kept, every)``.

    ``kept`` counts the rows of the scene's own model (with its ``max_contact_points`` cap, if
    any); ``every`` those of the same model without the cap. ``every - kept`` active contacts
    were dropped by the cap; 0 means the cap cost nothing at this state. Diagnostic for benches
    and tests (two collision passes), not for the stepping loop.
    """
    m_cap = mjx.put_model(scene.mj_model, impl="jax")
    mm = scene.mj_model.__copy__()
    nid = mujoco.mj_name2id(mm, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    if nid >= 0:
        mm.numeric_data[mm.numeric_adr[nid]] = -1
    m_all = mjx.put_model(mm, impl="jax")
    f = jnp.float32

    def count(m):
        d = mjx.make_data(m).replace(qpos=jnp.asarray(qpos, f), mocap_pos=jnp.asarray(mocap_pos, f),
                                     mocap_quat=jnp.asarray(mocap_quat, f))
        c = mjx.collision(m, mjx.kinematics(m, d))._impl.contact
        return jnp.sum(c.dist < c.includemargin)
    return count(m_cap), count(m_all)

