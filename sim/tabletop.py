"""Embedded MuJoCo tabletop benchmark: 4 LIBERO-shaped suites x 10 tasks, scripted multi-operator expert.

The paper evaluates on LIBERO (Spatial / Object / Goal / Long); it ships no simulator. This file is the small
stand-in that ships with the code (the project's design notes, "The embedded tabletop suite"): LIBERO's interface (7-D delta action,
8-D state, agentview + wrist RGB, 20 Hz, instruction, info["success"]) and four axes, plus per frame the agentview
image-plane center of the object to manipulate next (the CSD teacher target, Method §Stage 1, x, y in [0, 1000]).

Choices (the paper is silent):
- Tasks as data (tabletop_tasks.py); scene in code (one MJCF string per task, no assets). Gripper = slide joints
  x, y, z + yaw hinge + two slide fingers, all position actuators; grasping is friction only (cone="elliptic",
  impratio=10, from a feasibility probe of grasping on this stack).
- Action [dx, dy, dz, droll, dpitch, dyaw, gripper] in [-1, 1]: the eef position target is the current eef plus
  ACTION_SCALE_M * (dx, dy, dz), yaw likewise with ACTION_SCALE_YAW; droll and dpitch are accepted and IGNORED (the
  gripper only yaws); gripper +1 closes, -1 opens (LIBERO's sign), values between command a proportional opening.
- State (8,) = eef xyz, eef axis-angle (the gripper only yaws, so (0, 0, yaw)), the two finger openings.
- Look chosen for a from-scratch ViT at 128 px / patch 16 (a pre-project probe: a tiny random-init SmolVLM learned
  3x3 localisation of plain shapes, not of textured scenes with objects smaller than a patch): untextured grey
  table, white plate, brown basket, six saturated colours, 9 cm objects (top faces 20-23 px wide in the 128 px
  agentview), a camera 65 degrees above the table framing the workspace (which spans image y 140-890), no shadows,
  no multisampling.
- Success (LIBERO-like, the episode terminates on it): "on"/"in" = object resting on the plate / inside the basket
  and not touched by a finger; "stack" = on top of the other cube; "push" = moved 10 cm towards the camera;
  "lift" = held 8 cm up. Long tasks advance `subtask` when the current predicate holds; success needs all at once.
- target_center = projection of the current sub-task's object center; target_visible = inside the image and the
  camera ray to that center hits the object first (the gripper can occlude it).
- Layouts, two protocols (make_env(..., layouts=)): "libero", the default, is LIBERO's: each task has one nominal
  scene (tabletop_tasks.SCENES; LIBERO's BDDL files fix each task's scene and draw its init states inside regions
  2-5 cm a side), and each episode moves every object uniformly inside +-2.5 cm of its place (cubes also turn by
  up to +-15 degrees) and every receptacle inside +-1 cm, redrawn until the task's rule holds (libero_layout).
  "random" draws every Spatial, Object and Long layout anywhere on the table (Goal: its one layout, jittered
  1.5 cm): a stress test of position generalisation, in the spirit of LIBERO-PRO and LIBERO-Plus; it reproduces
  the layouts of the suite's first version seed for seed.
- Evaluation init states: NUM_INIT_STATES per task from rng stream (suite, task, 0, i); demonstration layouts from
  stream (suite, task, 1, seed): separate streams, so a demo never replays an evaluation state (on either
  protocol; on "libero" both are draws inside the same boxes).
- Expert (expert.py): ACT-style waypoint tables (scripted_policy.py), purely time-indexed. Three operator styles
  differ in approach side (left / right / top), approach height, speed (2x range) and gripper dwell. They are
  genuinely multimodal in time: the per-step mean of the three styles' actions is at the mean of three different
  phases, so it closes the fingers above or beside the object and rarely grasps (`--expert` prints its success).

Run (the CLI lives in expert.py, which drives this env):
    python -m sim.expert --list
    python -m sim.expert --expert --suite all --episodes 5 --seed 0 [--layouts random]
    python -m sim.expert --bench
"""
import os
import weakref

os.environ.setdefault("MUJOCO_GL", "egl")
import gymnasium
import mujoco
import numpy as np

from sim.tabletop_tasks import COLORS, GOAL_LAYOUT, SUITES  # the 40 tasks, as data

NUM_INIT_STATES = 50
CONTROL_HZ = 20
PHYSICS_DT = 0.002
SUBSTEPS = int(round(1.0 / CONTROL_HZ / PHYSICS_DT))  # 25 physics steps per control step
ACTION_SCALE_M = 0.02  # metres of eef motion per unit action per step (0.4 m/s at |a| = 1)
ACTION_SCALE_YAW = 0.2  # rad per unit dyaw per step
FINGER_OPEN = 0.07  # m, each finger's opening at gripper = -1
HALF = 0.045  # object half size (9 cm cubes; cylinders 9 cm wide and tall)
GRASP_Z = 0.05  # eef height when grasping a resting object (fingertips 3 cm above the table)
PLATE_R, PLATE_H = 0.08, 0.012  # plate radius, thickness
BASKET_IN, BASKET_WALL, BASKET_H = 0.08, 0.008, 0.06  # basket inner half size, wall thickness, wall height
WORKSPACE = np.array([[-0.24, 0.24], [-0.21, 0.21]])  # x, y range of object centers
EEF_LOW = np.array([-0.3, -0.3, 0.03])
EEF_HIGH = np.array([0.3, 0.3, 0.32])
HOME = np.array([0.0, 0.12, 0.3])
EXPERT_STYLES = ("left_low_fast", "right_mid", "top_high_slow")
STEP_LIMITS = {"tabletop_spatial": 250, "tabletop_object": 250, "tabletop_goal": 250, "tabletop_long": 500}


# ----------------------------------------------------------------------------- layouts
# Minimum center distances (m): open fingers reach 8 cm from a grasped object's center, the flat plate can be
# reached over, the basket walls cannot.
MIN_DIST = {("obj", "obj"): 0.16, ("obj", "plate"): 0.16, ("basket", "obj"): 0.2, ("basket", "plate"): 0.22}
EXTENT = {"obj": HALF, "plate": PLATE_R, "basket": BASKET_IN + BASKET_WALL}
LAYOUTS = ("libero", "random")  # the protocols: one nominal scene per task, perturbed (default) | anywhere on the table
PERTURB = {"obj": 0.025, "receptacle": 0.01, "yaw": np.deg2rad(15)}  # libero: half-widths of the init boxes (m, rad)


def _far_enough(pos, kind, items):
    return all(np.linalg.norm(pos - p) >= MIN_DIST[tuple(sorted((kind, k)))] for p, k in items)


def _in_ws(pos, r=0.0):
    return WORKSPACE[0, 0] + r <= pos[0] <= WORKSPACE[0, 1] - r and WORKSPACE[1, 0] + r <= pos[1] <= WORKSPACE[1, 1] - r


def _relation_holds(pos, land, other, rel):
    d = pos - land
    if rel == "left":
        return d[0] < -0.09 and abs(d[1]) < 0.06
    if rel == "right":
        return d[0] > 0.09 and abs(d[1]) < 0.06
    if rel == "front":
        return d[1] < -0.09 and abs(d[0]) < 0.06
    if rel == "behind":
        return d[1] > 0.09 and abs(d[0]) < 0.06
    seg = other - land  # between: close to the segment's middle part
    t = np.dot(d, seg) / np.dot(seg, seg)
    return 0.25 < t < 0.75 and np.linalg.norm(d - t * seg) < 0.05


def random_layout(task, rng):
    """layouts="random": {name: (x, y)} drawn anywhere on the table under the task's rule (Goal: its one layout,
    jittered 1.5 cm); raises after too many rejections."""
    if task.layout[0] == "goal":  # one layout, per-state jitter of 1.5 cm (LIBERO-goal: same scene, new goal)
        return {k: np.array(v) + rng.uniform(-0.015, 0.015, 2) for k, v in GOAL_LAYOUT.items()}
    for _ in range(2000):
        out, items = {}, []
        for rec in task.receptacles:
            p = rng.uniform(WORKSPACE[:, 0], WORKSPACE[:, 1])
            if _in_ws(p, EXTENT[rec] - 0.04) and _far_enough(p, rec, items):
                out[rec] = p
                items.append((p, rec))
        if len(out) < len(task.receptacles):
            continue
        names = [n for n, _, _ in task.objects]
        if task.layout[0] == "relation":
            _, land, rel = task.layout
            other = out["basket" if land == "plate" else "plate"]
            if rel == "between":
                if np.linalg.norm(out["plate"] - out["basket"]) < 0.33:
                    continue
                p = out[land] + (other - out[land]) * rng.uniform(0.45, 0.55)
            else:
                step = {"left": (-1, 0), "right": (1, 0), "front": (0, -1), "behind": (0, 1)}[rel]
                near = MIN_DIST[tuple(sorted(("obj", land)))]
                p = out[land] + np.array(step) * rng.uniform(near + 0.01, near + 0.04) + rng.uniform(-0.02, 0.02, 2)
            if not (_in_ws(p) and _far_enough(p, "obj", items)):
                continue
            out[names[0]] = p
            items.append((p, "obj"))
            names = names[1:]
        for n in names:
            for _ in range(200):
                p = rng.uniform(WORKSPACE[:, 0], WORKSPACE[:, 1])
                if not _far_enough(p, "obj", items):
                    continue
                if task.layout[0] == "relation" and _relation_holds(p, out[task.layout[1]], other, task.layout[2]):
                    continue  # identical distractors must not satisfy the named relation
                out[n] = p
                items.append((p, "obj"))
                break
        if len(out) == len(task.objects) + len(task.receptacles):
            return out
    raise RuntimeError(f"could not sample a layout for task {task.name}")


def scene_ok(task, pos):
    """Whether {name: (x, y)} keeps the task's rule: every pair at least MIN_DIST apart, everything on the table, and
    for Spatial the named relation held by the target (the first object) and by neither identical distractor."""
    items = [(np.asarray(pos[n]), "obj") for n, _, _ in task.objects] + [(np.asarray(pos[r]), r)
                                                                        for r in task.receptacles]
    for i, (p, k) in enumerate(items):
        if not _far_enough(p, k, items[i + 1:]) or not _in_ws(p, 0.0 if k == "obj" else EXTENT[k] - 0.04):
            return False
    if task.layout[0] == "relation":
        _, land, rel = task.layout
        other = pos["basket" if land == "plate" else "plate"]
        holds = [_relation_holds(np.asarray(pos[n]), np.asarray(pos[land]), np.asarray(other), rel)
                 for n, _, _ in task.objects]
        return holds[0] and not any(holds[1:])
    return True


def libero_layout(task, rng):
    """layouts="libero": the task's nominal scene (tabletop_tasks.SCENES) with every object moved uniformly inside a
    box of +-PERTURB["obj"] around its nominal position and every receptacle inside +-PERTURB["receptacle"]
    (LIBERO's BDDL init regions, 2-5 cm a side); draws that break scene_ok are redrawn, so the box is sampled
    uniformly where the task's rule holds. Returns ({name: (x, y)}, {object name: yaw}); cubes turn by up to
    +-PERTURB["yaw"] (cylinders are symmetric)."""
    for _ in range(1000):
        pos = {n: np.array(xy) + rng.uniform(-1, 1, 2) * PERTURB["receptacle" if n in task.receptacles else "obj"]
               for n, xy in task.scene.items()}
        if scene_ok(task, pos):
            yaw = {n: rng.uniform(-1, 1) * PERTURB["yaw"] if shape == "cube" else 0.0 for n, shape, _ in task.objects}
            return pos, yaw
    raise RuntimeError(f"could not perturb the scene of task {task.name}: its nominal scene has no margin")


def sample_layout(task, rng, layouts="libero"):
    """({name: (x, y)}, {object name: yaw}) of one episode under the protocol `layouts` (LAYOUTS)."""
    if layouts == "libero":
        return libero_layout(task, rng)
    if layouts == "random":
        return random_layout(task, rng), {n: 0.0 for n, _, _ in task.objects}
    raise ValueError(f"layouts must be one of {LAYOUTS}, got {layouts!r}")


# ----------------------------------------------------------------------------- scene
def _rgba(c):
    return f"{c[0]} {c[1]} {c[2]} 1"


def build_mjcf(task, image_size=128):
    """One MJCF string per task: table, gripper, the task's objects and receptacles (positions set at reset)."""
    objs = []
    for name, shape, col in task.objects:
        size = f"{HALF} {HALF} {HALF}" if shape == "cube" else f"{HALF} {HALF}"
        gtype = "box" if shape == "cube" else "cylinder"
        objs.append(f'<body name="{name}" pos="0 0 {HALF}"><freejoint name="{name}"/>'
                    f'<geom name="{name}" type="{gtype}" size="{size}" rgba="{_rgba(COLORS[col])}" mass="0.08" '
                    f'condim="4" friction="1.2 0.01 0.001"/></body>')
    recs = []
    if "plate" in task.receptacles:
        recs.append(f'<body name="plate" pos="0 0 0"><geom name="plate" type="cylinder" size="{PLATE_R} '
                    f'{PLATE_H / 2}" pos="0 0 {PLATE_H / 2}" rgba="0.97 0.97 0.97 1"/></body>')
    if "basket" in task.receptacles:
        a, w, h = BASKET_IN, BASKET_WALL, BASKET_H
        col = 'rgba="0.4 0.22 0.06 1"'
        walls = [f'<geom name="basket" type="box" size="{a + w} {a + w} 0.005" pos="0 0 0.005" {col}/>']
        for i, (x, y, sx, sy) in enumerate([(a + w / 2, 0, w / 2, a + w), (-a - w / 2, 0, w / 2, a + w),
                                            (0, a + w / 2, a + w, w / 2), (0, -a - w / 2, a + w, w / 2)]):
            walls.append(f'<geom name="basket_wall{i}" type="box" size="{sx} {sy} {h / 2}" '
                         f'pos="{x} {y} {h / 2}" {col}/>')
        recs.append('<body name="basket" pos="0 0 0">' + "".join(walls) + "</body>")
    pad = 'type="box" size="0.007 0.022 0.04" condim="4" friction="1.5 0.02 0.002" rgba="0.15 0.15 0.15 1"'
    return f"""
<mujoco model="tabletop_{task.name}">
  <compiler angle="radian"/>
  <option timestep="{PHYSICS_DT}" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="{image_size}" offheight="{image_size}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/></visual>
  <default><geom solref="0.004 1" solimp="0.95 0.99 0.001"/></default>
  <worldbody>
    <light directional="true" pos="0 0 2" dir="0 0.3 -1" diffuse="0.4 0.4 0.4" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.5" rgba="0.05 0.05 0.05 1"/>
    <geom name="table" type="box" size="0.42 0.32 0.02" pos="0 0.02 -0.02" rgba="0.5 0.5 0.5 1"/>
    <camera name="agentview" pos="0 -0.507 1.128" xyaxes="1 0 0 0 0.906 0.423" fovy="26"/>
    <body name="gripper" pos="0 0 0" gravcomp="1">
      <joint name="gx" type="slide" axis="1 0 0" range="{EEF_LOW[0]} {EEF_HIGH[0]}" armature="0.5"/>
      <joint name="gy" type="slide" axis="0 1 0" range="{EEF_LOW[1]} {EEF_HIGH[1]}" armature="0.5"/>
      <joint name="gz" type="slide" axis="0 0 1" range="{EEF_LOW[2] - 0.02} {EEF_HIGH[2]}" armature="0.5"/>
      <joint name="gyaw" type="hinge" axis="0 0 1" range="-3.2 3.2" armature="0.05"/>
      <geom name="palm" type="box" size="0.085 0.025 0.012" pos="0 0 0.075" mass="0.8" rgba="0.15 0.15 0.15 1"/>
      <geom name="wrist_link" type="cylinder" size="0.015 0.05" pos="0 0 0.13" mass="0.1" rgba="0.15 0.15 0.15 1"/>
      <site name="eef" pos="0 0 0" size="0.005" rgba="0 0 0 0"/>
      <camera name="wrist" pos="0 -0.07 0.065" xyaxes="1 0 0 0 0.94 0.34" fovy="80"/>
      <body name="finger_l" gravcomp="1"><joint name="fl" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN}"/>
        <geom name="finger_l" {pad} pos="-0.007 0 0.022" mass="0.05"/></body>
      <body name="finger_r" gravcomp="1"><joint name="fr" type="slide" axis="1 0 0" range="0 {FINGER_OPEN}"/>
        <geom name="finger_r" {pad} pos="0.007 0 0.022" mass="0.05"/></body>
    </body>
    {"".join(recs)}
    {"".join(objs)}
  </worldbody>
  <contact><exclude body1="finger_l" body2="finger_r"/></contact>
  <actuator>
    <position name="ax" joint="gx" kp="3000" kv="120" ctrlrange="{EEF_LOW[0]} {EEF_HIGH[0]}"/>
    <position name="ay" joint="gy" kp="3000" kv="120" ctrlrange="{EEF_LOW[1]} {EEF_HIGH[1]}"/>
    <position name="az" joint="gz" kp="3000" kv="120" ctrlrange="{EEF_LOW[2] - 0.02} {EEF_HIGH[2]}"/>
    <position name="ayaw" joint="gyaw" kp="40" kv="3" ctrlrange="-3.2 3.2"/>
    <position name="afl" joint="fl" kp="400" kv="12" forcerange="-12 12" ctrlrange="0 {FINGER_OPEN}"/>
    <position name="afr" joint="fr" kp="400" kv="12" forcerange="-12 12" ctrlrange="0 {FINGER_OPEN}"/>
  </actuator>
</mujoco>"""


# ----------------------------------------------------------------------------- environment
def _episode_rng(task, stream, i):
    """stream 0 = evaluation init states, stream 1 = demonstration seeds (never the same generator state)."""
    suite_id = list(SUITES).index(task.suite)
    return np.random.default_rng([suite_id, int(task.name.split("_")[1]), stream, int(i)])


class TabletopEnv(gymnasium.Env):
    """One task of one suite. obs: agentview_image, wrist_image (S, S, 3) uint8, state (8,) float32."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task, image_size=128, render=True, layouts="libero"):
        if layouts not in LAYOUTS:
            raise ValueError(f"layouts must be one of {LAYOUTS}, got {layouts!r}")
        self.task, self.suite, self.task_id = task, task.suite, SUITES[task.suite].index(task)
        self.layouts = layouts
        self.instruction, self.max_episode_steps = task.instruction, STEP_LIMITS[task.suite]
        self.image_size, self.render_images = image_size, render
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(task, image_size))
        self.data = mujoco.MjData(self.model)
        self.names = [n for n, _, _ in task.objects]
        body = lambda n: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, n)
        self.body = {n: body(n) for n in self.names + list(task.receptacles)}
        self.geom_body = self.model.geom_bodyid.copy()
        self.fingers = {mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f) for f in ("finger_l", "finger_r")}
        self.qadr = {n: self.model.jnt_qposadr[self.model.body_jntadr[self.body[n]]] for n in self.names}
        self.cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "agentview")
        self.renderer = None
        S = image_size
        spaces = {"state": gymnasium.spaces.Box(-np.inf, np.inf, (8,), np.float32)}
        if render:
            spaces["agentview_image"] = gymnasium.spaces.Box(0, 255, (S, S, 3), np.uint8)
            spaces["wrist_image"] = gymnasium.spaces.Box(0, 255, (S, S, 3), np.uint8)
        self.observation_space = gymnasium.spaces.Dict(spaces)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (7,), np.float32)

    # --- reset / step
    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        if "init_state" in options:
            i = int(options["init_state"])
            if not 0 <= i < NUM_INIT_STATES:
                raise ValueError(f"init_state must be in [0, {NUM_INIT_STATES}), got {i}")
            rng = _episode_rng(self.task, 0, i)
        else:
            rng = _episode_rng(self.task, 1, 0 if seed is None else seed)
        layout, yaw = sample_layout(self.task, rng, self.layouts)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for r in self.task.receptacles:
            m.body_pos[self.body[r]] = [*layout[r], 0.0]
        for n in self.names:
            c, s = np.cos(yaw[n] / 2), np.sin(yaw[n] / 2)  # a turn about z as a unit quaternion (w, x, y, z)
            d.qpos[self.qadr[n]:self.qadr[n] + 7] = [*layout[n], HALF, c, 0, 0, s]
        d.qpos[:4] = [*HOME, 0.0]
        d.qpos[4:6] = FINGER_OPEN
        d.ctrl[:] = [*HOME, 0.0, FINGER_OPEN, FINGER_OPEN]
        mujoco.mj_step(m, d, nstep=10)  # settle contacts
        self.init_pos = {n: d.xpos[self.body[n]].copy() for n in self.names}
        self.steps, self.subtask, self.first_lifted, self.first_touched = 0, 0, None, None
        self.held_target, self._success = False, False
        return self._obs(), self._info()

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite numbers [dx,dy,dz,droll,dpitch,dyaw,gripper], got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        d = self.data
        goal = np.clip(d.qpos[:3] + a[:3] * ACTION_SCALE_M, EEF_LOW, EEF_HIGH)
        finger = FINGER_OPEN * (1.0 - a[6]) / 2.0
        d.ctrl[:] = [*goal, d.qpos[3] + a[5] * ACTION_SCALE_YAW, finger, finger]  # a[3], a[4] ignored
        mujoco.mj_step(self.model, d, nstep=SUBSTEPS)
        self.steps += 1
        self._track()
        truncated = self.steps >= self.max_episode_steps and not self._success
        return self._obs(), float(self._success), self._success, truncated, self._info()

    # --- observation
    def state(self):
        q = self.data.qpos
        return np.array([q[0], q[1], q[2], 0.0, 0.0, q[3], q[4], q[5]], dtype=np.float32)

    def render_camera(self, camera):
        if self.renderer is None:
            self.renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            weakref.finalize(self, self.renderer.close)  # free the GL context before interpreter teardown
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                self.renderer.scene.flags[flag] = 0
        self.renderer.update_scene(self.data, camera=camera)
        return self.renderer.render().copy()

    def render(self):
        return self.render_camera("agentview")

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def _obs(self):
        obs = {"state": self.state()}
        if self.render_images:
            obs["agentview_image"] = self.render_camera("agentview")
            obs["wrist_image"] = self.render_camera("wrist")
        return obs

    def target_name(self):
        subs = self.task.subtasks
        return subs[min(self.subtask, len(subs) - 1)][1]

    def project(self, point):
        """World point -> ((x, y) in [0, 1000] on the agentview image, x right, y down), depth > 0 in front."""
        d = self.data
        R = d.cam_xmat[self.cam].reshape(3, 3)
        v = R.T @ (np.asarray(point) - d.cam_xpos[self.cam])  # camera frame: x right, y up, looks along -z
        f = 1.0 / np.tan(np.deg2rad(self.model.cam_fovy[self.cam]) / 2)
        depth = -v[2]
        xy = np.array([500 * (1 + f * v[0] / depth), 500 * (1 - f * v[1] / depth)], dtype=np.float32)
        return xy, depth

    def _info(self):
        name = self.target_name()
        p = self.data.xpos[self.body[name]]
        xy, depth = self.project(p)
        visible = bool(depth > 0 and np.all((xy >= 0) & (xy <= 1000)))
        if visible:  # occlusion test: the first geom on the camera ray must belong to the target
            geom = np.zeros(1, np.int32)
            origin = self.data.cam_xpos[self.cam]
            mujoco.mj_ray(self.model, self.data, origin, p - origin, None, 1, -1, geom)
            visible = bool(geom[0] >= 0 and self.geom_body[geom[0]] == self.body[name])
        return {"success": self._success, "target_center": np.clip(xy, 0, 1000), "target_visible": visible,
                "subtask": self.subtask, "instruction": self.instruction, "grasped": self.grasped()}

    # --- contacts, sub-task progress, success, failure analysis
    def _finger_contacts(self):
        """{object name: set of finger geom ids touching it}."""
        d, out = self.data, {}
        g1, g2 = d.contact.geom1[:d.ncon], d.contact.geom2[:d.ncon]
        for a, b in zip(g1, g2):
            if a in self.fingers or b in self.fingers:
                finger, other = (a, b) if a in self.fingers else (b, a)
                body = self.geom_body[other]
                for n in self.names:
                    if self.body[n] == body:
                        out.setdefault(n, set()).add(int(finger))
        return out

    def grasped(self):
        """Name of the object pinched by both fingers and off the table, else None."""
        for n, f in self._finger_contacts().items():
            if len(f) == 2 and self.data.xpos[self.body[n]][2] > HALF + 0.01:
                return n
        return None

    def _holds(self, sub, touching):
        kind, obj, dest = sub
        p = self.data.xpos[self.body[obj]]
        free = obj not in touching
        if kind == "on":
            c = self.model.body_pos[self.body["plate"]]
            return free and np.linalg.norm(p[:2] - c[:2]) < PLATE_R - 0.01 and p[2] < PLATE_H + HALF + 0.02
        if kind == "in":
            c = self.model.body_pos[self.body["basket"]]
            return free and np.all(np.abs(p[:2] - c[:2]) < BASKET_IN) and p[2] < 0.01 + HALF + 0.03
        if kind == "stack":
            q = self.data.xpos[self.body[dest]]
            return free and np.linalg.norm(p[:2] - q[:2]) < 0.035 and 2 * HALF - 0.01 < p[2] - q[2] < 2 * HALF + 0.02
        if kind == "push":
            return p[1] < self.init_pos[obj][1] - 0.10 and p[2] < HALF + 0.01
        if kind == "lift":
            return p[2] > HALF + 0.08 and len(touching.get(obj, ())) == 2
        raise ValueError(f"unknown sub-task kind {kind!r}")

    def _track(self):
        touching, subs, before = self._finger_contacts(), self.task.subtasks, self.subtask
        while self.subtask < len(subs) and self._holds(subs[self.subtask], touching):
            self.subtask += 1
        self._success = self.subtask == len(subs) and all(self._holds(s, touching) for s in subs)
        if self.subtask != before:  # failure analysis is per sub-task: forget what the last one touched
            self.first_lifted, self.first_touched, self.held_target = None, None, False
        if self.first_touched is None and touching:
            self.first_touched = next(iter(touching))
        held = self.grasped()
        if held is not None and self.data.xpos[self.body[held]][2] > HALF + 0.025:
            self.first_lifted = self.first_lifted or held
            self.held_target = self.held_target or held == self.target_name()

    def failure_reason(self):
        """'none' on success; else the first thing that went wrong, judged on the current sub-task's target."""
        if self._success:
            return "none"
        kind = self.task.subtasks[min(self.subtask, len(self.task.subtasks) - 1)][0]
        first = self.first_touched if kind == "push" else self.first_lifted
        if first is not None and first != self.target_name() and not self.held_target:
            return "wrong_object"
        if first is None:
            return "nothing_grasped"
        if self.held_target and self.grasped() != self.target_name():
            return "dropped"
        return "other"


def make_env(suite, task_id, image_size=128, render=True, layouts="libero", env_class=TabletopEnv):
    """One task's environment; layouts picks the protocol (LAYOUTS; the module docstring, "Layouts"). env_class:
    TabletopEnv or a subclass that also measures something (analysis/approach_eval.py)."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; expected one of {list(SUITES)}")
    if not 0 <= task_id < len(SUITES[suite]):
        raise ValueError(f"task_id must be in [0, {len(SUITES[suite])}) for {suite}, got {task_id}")
    if image_size < 16:
        raise ValueError(f"image_size must be >= 16, got {image_size}")
    return env_class(SUITES[suite][task_id], image_size=image_size, render=render, layouts=layouts)
