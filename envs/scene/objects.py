"""Object library: one MJCF body per object slot, built from primitives.

Every object is one body named ``obj{i}`` whose origin is its *resting reference point*:
free objects (cube, container, peg) have a free joint and rest with origin z = ``REST_Z[kind]``;
fixed objects (target, bin, box_hole, stick) are mocap bodies (pose per world in
``mocap_pos``/``mocap_quat``, so layouts vary without recompiling) with origin on the table;
a button is a free base welded to a mocap anchor (it has both a free joint and a mocap id).

Geoms with ``group`` 0..2 are drawn by the renderer; group 3 geoms are collision-only
(e.g. the box inside the round button cap, since MJX has no box-cylinder collider).
Contact bits: see ``franka.py``.  Sizes (metres):

* cube: 4 cm box, density 1000 (64 g).
* container: upside-down open-bottom box, inner half-width 0.032 (covers a cube with 1.2 cm
  clearance), inner height 0.055, 3 mm walls + top plate, and a 2.4 cm square knob on top
  (grip the knob to lift the container off the cube).
* button: square base 7 cm (free body welded to a mocap anchor; place both), round cap r 2 cm
  on a vertical slide joint with a spring (300 N/m); press depth = the slide qpos (0..12 mm).
* target: flat disc r 5 cm, 1 mm thick, visual only (cubes rest on the table through it).
* bin: board with a square hole: 2 cm high frame, outer half 0.1, hole half 0.06.
* peg: 2 x 5 cm two-tone bar (2 geoms), 2 cm square section, axis along local x; condim 4
  (torsional friction: pads hold it against turning about the closing axis).
* box_hole: tunnel along local y (a peg is inserted from the left or the right side):
  outer 8 cm x 8 cm x 6 cm, square hole of half 0.019 centred at z = 0.03 (9 mm clearance
  around the 2 cm peg: the primitive box has no chamfer to guide a peg held a few degrees off).
* stick: upright capsule r 1 cm, 12 cm tall.
"""

KINDS = ("cube", "container", "button", "target", "bin", "peg", "box_hole", "stick")
FREE_KINDS = ("cube", "container", "peg")

CUBE_HALF = 0.02
CONTAINER_INNER, CONTAINER_WALL, CONTAINER_HEIGHT = 0.032, 0.003, 0.055
BUTTON_BASE_HALF, BUTTON_BASE_H, BUTTON_CAP_R, BUTTON_CAP_H = 0.035, 0.015, 0.02, 0.012
BUTTON_TRAVEL, BUTTON_STIFFNESS = 0.012, 300.0
TARGET_R = 0.05
BIN_OUTER, BIN_HOLE, BIN_H = 0.1, 0.06, 0.02
PEG_HALF_LEN, PEG_HALF = 0.05, 0.01
BOXHOLE_OUTER, BOXHOLE_H, BOXHOLE_HOLE = 0.04, 0.06, 0.019
STICK_R, STICK_H = 0.01, 0.12
PEG_ARMATURE = 2e-5

REST_Z = {
    "cube": CUBE_HALF, "container": 0.0, "button": 0.0, "target": 0.0, "bin": 0.0,
    "peg": PEG_HALF, "box_hole": 0.0, "stick": 0.0,
}
DEFAULT_RGBA = {
    "cube": (0.85, 0.15, 0.15, 1.0), "container": (0.55, 0.4, 0.25, 1.0),
    "button": (0.8, 0.1, 0.1, 1.0), "target": (0.55, 0.2, 0.7, 1.0),
    "bin": (0.45, 0.45, 0.5, 1.0), "peg": (0.9, 0.6, 0.1, 1.0),
    "box_hole": (0.3, 0.5, 0.8, 1.0), "stick": (0.35, 0.25, 0.15, 1.0),
}
PEG_SECOND_RGBA = (0.15, 0.35, 0.85, 1.0)
BUTTON_BASE_RGBA = (0.3, 0.3, 0.3, 1.0)

_FREE = 'contype="4" conaffinity="7" condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.99 0.995 0.001"'
# Free objects that do not touch each other (SceneSpec.object_contacts=False): MJX's cost is
# dominated by box-box pairs, and tasks that never stack or pile objects do not need them.
_FREE_NO_OBJ = _FREE.replace('conaffinity="7"', 'conaffinity="3"')
_FIXED = 'contype="8" conaffinity="6" condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.99 0.995 0.001"'
_CAP = 'contype="8" conaffinity="2" condim="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.99 0.995 0.001"'
_VIS = 'contype="0" conaffinity="0"'
# The box with the tunnel: smooth (friction 0.3) and a little softer than the default, with
# priority over whatever touches it, so a peg pushed in slides along the walls instead of
# wedging between a finger pad and the tunnel's edge (a stiff pad-peg-box loop that the
# 4-iteration solver resolved with a 300 rad/s kick).
_BOXHOLE = ('contype="8" conaffinity="6" condim="3" priority="1" friction="0.3 0.005 0.0001" '
            'solref="0.02 1" solimp="0.95 0.99 0.001"')


def _knob(free: str) -> str:
    """Contact attributes of a container's knob: the default friction of the finger pads (1.5)
    but a softer impedance (solimp 0.9 instead of 0.99), with priority over the pads. The
    knob pinched between the two stiff pads ping-ponged: each pad's contact pushed the light
    container (40 g, rotating about its base edge) clear of itself within one 5 ms substep,
    into the other pad, and the 4-iteration solver turned the alternation into 10-1000 rad/s
    spins (BADQACC). Measured on open-loop replays of 24 logged knob grasps: velocity spikes
    > 1 m/s or rad/s in 21 of them before, 5 after; more container mass did not help."""
    return (free.replace('friction="1 0.005 0.0001"', 'friction="1.5 0.005 0.0001"')
                .replace('solimp="0.99 0.995 0.001"', 'solimp="0.9 0.95 0.001"') + ' priority="1"')


def _cube(free: str) -> str:
    """A cube's contacts: softer impedance (solimp 0.9) that dominates every pair it is in
    (solmix 100: MuJoCo/MJX mix solimp by solmix weight; friction stays the pair's maximum, so
    pads hold with 1.5 and the table drags with 1). The same pad ping-pong as the knob
    (``_knob``) shot cubes off at 20-140 m/s in VideoRepick demonstrations' grasps (open-loop
    replays of 10 logged grasps: 4 spikes > 10 m/s before, none after)."""
    return free.replace('solimp="0.99 0.995 0.001"', 'solimp="0.9 0.95 0.001"') + ' solmix="100"'


def _rgba(c):
    return " ".join(f"{v:g}" for v in c)


def _box(name, size, pos, rgba, col, extra=""):
    return (f'<geom name="{name}" type="box" size="{size[0]:g} {size[1]:g} {size[2]:g}" '
            f'pos="{pos[0]:g} {pos[1]:g} {pos[2]:g}" rgba="{_rgba(rgba)}" {col} {extra}/>')


def object_xml(i: int, kind: str, pos, object_contacts: bool = True) -> str:
    """MJCF ``<body>`` of object slot ``i`` of ``kind``, placed at ``pos`` (x, y, z)."""
    n = f"obj{i}"
    free = _FREE if object_contacts else _FREE_NO_OBJ
    c = DEFAULT_RGBA[kind]
    p = f'pos="{pos[0]:g} {pos[1]:g} {pos[2]:g}"'
    if kind == "cube":
        h = CUBE_HALF
        geom = _box(n + "_box", (h, h, h), (0, 0, 0), c, _cube(free), 'density="1000"')
        return f'<body name="{n}" {p}><freejoint name="{n}_free"/>{geom}</body>'
    if kind == "container":
        a, t, hgt = CONTAINER_INNER, CONTAINER_WALL, CONTAINER_HEIGHT
        o = a + t
        walls = [
            _box(f"{n}_wall_px", (t, o, hgt / 2), (a + t, 0, hgt / 2), c, free, 'density="300"'),
            _box(f"{n}_wall_nx", (t, o, hgt / 2), (-a - t, 0, hgt / 2), c, free, 'density="300"'),
            _box(f"{n}_wall_py", (a, t, hgt / 2), (0, a + t, hgt / 2), c, free, 'density="300"'),
            _box(f"{n}_wall_ny", (a, t, hgt / 2), (0, -a - t, hgt / 2), c, free, 'density="300"'),
            _box(f"{n}_top", (o, o, t), (0, 0, hgt + t), c, free, 'density="300"'),
            _box(f"{n}_knob", (0.012, 0.012, 0.015), (0, 0, hgt + 2 * t + 0.015), c, _knob(free), 'density="300"'),
        ]
        return f'<body name="{n}" {p}><freejoint name="{n}_free"/>{"".join(walls)}</body>'
    if kind == "button":
        # MJX places children of mocap bodies from the model's body_pos (not mocap_pos), so the
        # base is a free body welded to a geom-less mocap anchor (``button_weld_xml``) and the
        # spring-loaded cap is an ordinary child of the base.
        b, bh, r, ch = BUTTON_BASE_HALF, BUTTON_BASE_H, BUTTON_CAP_R, BUTTON_CAP_H
        cap_z = bh + ch / 2
        base = _box(n + "_base", (b, b, bh / 2), (0, 0, bh / 2), BUTTON_BASE_RGBA, _FIXED, 'mass="1.5"')
        return (f'<body name="{n}_anchor" {p} mocap="true"/>'
                f'<body name="{n}" {p} gravcomp="1"><freejoint name="{n}_free"/>{base}'
                f'<body name="{n}_cap" pos="0 0 {cap_z:g}" gravcomp="1">'
                f'<inertial mass="0.02" pos="0 0 0" diaginertia="2e-6 2e-6 2e-6"/>'
                f'<joint name="{n}_press" type="slide" axis="0 0 -1" range="0 {BUTTON_TRAVEL:g}" '
                f'stiffness="{BUTTON_STIFFNESS:g}" springref="0" damping="2" armature="0.01"/>'
                f'<geom name="{n}_cap" type="cylinder" size="{r:g} {ch / 2:g}" rgba="{_rgba(c)}" {_VIS}/>'
                f'<geom name="{n}_cap_col" type="box" size="{0.8 * r:g} {0.8 * r:g} {ch / 2:g}" group="3" '
                f'rgba="{_rgba(c)}" {_CAP}/>'
                f'</body></body>')
    if kind == "target":
        return (f'<body name="{n}" {p} mocap="true"><geom name="{n}_disc" type="cylinder" '
                f'size="{TARGET_R:g} 0.0005" pos="0 0 0.0005" rgba="{_rgba(c)}" {_VIS}/></body>')
    if kind == "bin":
        o, hole, h = BIN_OUTER, BIN_HOLE, BIN_H
        w = (o - hole) / 2
        parts = [
            _box(f"{n}_px", (w, o, h / 2), (hole + w, 0, h / 2), c, _FIXED),
            _box(f"{n}_nx", (w, o, h / 2), (-hole - w, 0, h / 2), c, _FIXED),
            _box(f"{n}_py", (hole, w, h / 2), (0, hole + w, h / 2), c, _FIXED),
            _box(f"{n}_ny", (hole, w, h / 2), (0, -hole - w, h / 2), c, _FIXED),
        ]
        return f'<body name="{n}" {p} mocap="true">{"".join(parts)}</body>'
    if kind == "peg":
        L, h = PEG_HALF_LEN, PEG_HALF
        # condim 4 with torsional friction 0.03 m (a ~2 cm pad patch at friction 1.5): without it
        # the bar held off its centre crept about the closing axis under its own gravity torque
        # (~0.2 degrees per control step with the arm at rest) and slid out of the pads
        peg_col = free.replace('condim="3" friction="1 0.005 0.0001"', 'condim="4" friction="1 0.03 0.0001"')
        head = _box(n + "_head", (L / 2, h, h), (L / 2, 0, 0), c, peg_col, 'density="600"')
        tail = _box(n + "_tail", (L / 2, h, h), (-L / 2, 0, 0), PEG_SECOND_RGBA, peg_col, 'density="600"')
        # armature 2e-5 kg m^2 on the free joint (adds 2e-5 kg to the 24 g translation, a 2 cm
        # square bar's roll inertia is 1.6e-6): an edge impulse in the box's tunnel otherwise spun
        # the released bar to ~100 rad/s in one 5 ms physics step (BADQACC)
        return (f'<body name="{n}" {p}><joint name="{n}_free" type="free" armature="{PEG_ARMATURE:g}"/>'
                f'{head}{tail}</body>')
    if kind == "box_hole":
        o, H, a = BOXHOLE_OUTER, BOXHOLE_H, BOXHOLE_HOLE
        zc = H / 2
        side = (o - a) / 2
        bottom = zc - a
        top = H - (zc + a)
        parts = [
            _box(f"{n}_bottom", (o, o, bottom / 2), (0, 0, bottom / 2), c, _BOXHOLE),
            _box(f"{n}_top", (o, o, top / 2), (0, 0, H - top / 2), c, _BOXHOLE),
            _box(f"{n}_px", (side, o, a), (a + side, 0, zc), c, _BOXHOLE),
            _box(f"{n}_nx", (side, o, a), (-a - side, 0, zc), c, _BOXHOLE),
        ]
        return f'<body name="{n}" {p} mocap="true">{"".join(parts)}</body>'
    if kind == "stick":
        return (f'<body name="{n}" {p} mocap="true"><geom name="{n}_rod" type="capsule" '
                f'fromto="0 0 0 0 0 {STICK_H:g}" size="{STICK_R:g}" rgba="{_rgba(c)}" {_FIXED}/></body>')
    raise ValueError(f"kind: unknown object kind {kind!r} (valid: {', '.join(KINDS)})")


def button_weld_xml(i: int) -> str:
    """Equality holding button ``i``'s free base at its mocap anchor (per-world pose)."""
    return f'<weld body1="obj{i}" body2="obj{i}_anchor" solref="0.01 1" solimp="0.95 0.99 0.001"/>'
