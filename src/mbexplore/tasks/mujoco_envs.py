"""The MuJoCo environments of the halfcheetah, walker2d and reacher tasks (SPEC task table).

Imported only when one of these environments is built (it imports ``mujoco``
and gymnasium's MuJoCo environments); the tasks' torch functions live in
``halfcheetah.py``, ``walker2d.py`` and ``reacher.py``.

Common to all three:

* Observations are float32, as the replay buffer and the planner hold them.
* The reward is the SPEC reward, computed here from the simulator's own
  float64 quantities (root displacement, joint velocity, MuJoCo's site
  position), independently of the torch functions the planner scores with;
  the tests check that both agree on real transitions.
* Termination (walker2d) is decided on the float32 observation, with float32
  thresholds, so the planner's termination function agrees exactly.
* ``extra_state()`` / ``load_extra_state()`` return and restore what the env
  keeps outside the simulator, for :mod:`mbexplore.tasks.mujoco_support`.
"""

from __future__ import annotations

import math
import os
import re

import mujoco
import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from gymnasium.spaces import Box

from mbexplore.tasks import reacher as reacher_task
from mbexplore.tasks import walker2d as walker_task


def _float32_box(size: int) -> Box:
    return Box(low=-np.inf, high=np.inf, shape=(size,), dtype=np.float32)


def _control_cost(action: np.ndarray, weight: float) -> float:
    return weight * float(np.sum(np.square(np.asarray(action, dtype=np.float64))))


# ----------------------------------------------------------------- halfcheetah


class PetsHalfCheetahEnv(HalfCheetahEnv):
    """Gymnasium's HalfCheetah-v5 model with the PETS observation and reward (thesis 4.5.2).

    Observation (18): ``[v, qpos[1:] (8), qvel (9)]`` where ``v`` is the root's
    forward velocity over the last control step, ``(x_t+1 - x_t) / dt``, as
    the thesis's mbrl-lib ``pets_halfcheetah`` computes it (0 right after a
    reset). Reward ``v - 0.1 ||a||^2``; with ``target_velocity`` ``v_d`` the
    velocity-tracking transfer reward ``10 exp(-0.3 |v - v_d|) - 0.1 ||a||^2``
    (thesis 5.5). Never terminates. Reset: the model's initial pose plus
    N(0, 0.001^2) noise on qpos and qvel (the thesis's reset), drawn from
    ``np_random``.
    """

    def __init__(self, target_velocity: float | None = None, **kwargs):
        self.target_velocity = target_velocity
        self._velocity = 0.0
        super().__init__(reset_noise_scale=0.001, **kwargs)
        self.observation_space = _float32_box(18)

    def _initialize_simulation(self):
        # MuJoCo 4 deprecates the asset's compiler attribute settotalmass (a warning and
        # a MUJOCO_LOG.TXT in the working directory at every load); compile without it
        # and scale to the same total mass afterwards, as MuJoCo advises.
        with open(self.fullpath) as f:
            xml = f.read()
        total_mass = re.search(r'\s+settotalmass="([^"]+)"', xml)
        if total_mass is None or int(mujoco.__version__.split(".")[0]) < 4:
            return super()._initialize_simulation()
        model = mujoco.MjModel.from_xml_string(xml.replace(total_mass.group(0), ""))
        data = mujoco.MjData(model)
        mujoco.mj_setTotalmass(model, float(total_mass.group(1)))
        mujoco.mj_setConst(model, data)
        # The compiler's statistics of the scaled model (the solver scales by meaninertia):
        # the mean mass of the bodies and the mean diagonal of the mass matrix at qpos0.
        model.stat.meanmass = float(model.body_mass[1:].mean())
        mujoco.mj_forward(model, data)
        unit, column = np.zeros(model.nv), np.zeros(model.nv)
        diagonal = []
        for i in range(model.nv):
            unit[:] = 0.0
            unit[i] = 1.0
            mujoco.mj_mulM(model, data, column, unit)
            diagonal.append(column[i])
        model.stat.meaninertia = float(np.mean(diagonal))
        mujoco.mj_resetData(model, data)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, data

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([[self._velocity], self.data.qpos[1:], self.data.qvel]).astype(np.float32)

    def step(self, action):
        x_before = float(self.data.qpos[0])
        self.do_simulation(action, self.frame_skip)
        self._velocity = (float(self.data.qpos[0]) - x_before) / self.dt
        ctrl_cost = _control_cost(action, 0.1)
        if self.target_velocity is None:
            reward = self._velocity - ctrl_cost
        else:
            reward = 10.0 * math.exp(-0.3 * abs(self._velocity - self.target_velocity)) - ctrl_cost
        if self.render_mode == "human":
            self.render()
        info = {"x_position": float(self.data.qpos[0]), "x_velocity": self._velocity, "reward_ctrl": -ctrl_cost}
        return self._get_obs(), reward, False, False, info

    def reset_model(self) -> np.ndarray:
        scale = self._reset_noise_scale
        qpos = self.init_qpos + scale * self.np_random.standard_normal(self.model.nq)
        qvel = self.init_qvel + scale * self.np_random.standard_normal(self.model.nv)
        self.set_state(qpos, qvel)
        self._velocity = 0.0
        return self._get_obs()

    def extra_state(self) -> dict:
        return {"velocity": self._velocity}

    def load_extra_state(self, state: dict) -> None:
        self._velocity = state["velocity"]


# ----------------------------------------------------------------- walker2d


WALKER_MODEL_FILE = "walker2d.xml"
"""Gymnasium's Walker2d model of v2-v4 (right foot friction 0.9, left 1.9), which the thesis ran
(``gym___Walker2d-v2`` in its run configs); v5's own model gives both feet 1.9."""


class SpecWalker2dEnv(Walker2dEnv):
    """Gymnasium's Walker2d-v5 environment on the v2-v4 model, with the thesis's reward and termination (SPEC).

    Observation (17): gymnasium's, ``[qpos[1:] (8), clip(qvel, -10, 10) (9)]``
    (obs[0] height, obs[1] torso angle, obs[8] forward velocity). Reward
    ``direction * vx + 1 - 0.001 ||a||^2`` with ``vx`` the clipped root
    x-velocity: ``direction`` +1 is the task, -1 the ``backwards`` transfer
    task. Terminated when the height leaves (0.8, 2.0) or the angle leaves
    (-1, 1), decided on the float32 observation. Reset as in Walker2d-v5.
    """

    def __init__(self, direction: float = 1.0, **kwargs):
        self.direction = float(direction)
        super().__init__(**{"xml_file": WALKER_MODEL_FILE, **kwargs})
        self.observation_space = _float32_box(17)

    def _get_obs(self) -> np.ndarray:
        return super()._get_obs().astype(np.float32)

    def step(self, action):
        self.do_simulation(action, self.frame_skip)
        obs = self._get_obs()
        forward_velocity = float(np.clip(self.data.qvel[0], -10.0, 10.0))
        ctrl_cost = _control_cost(action, 0.001)
        reward = self.direction * forward_velocity + 1.0 - ctrl_cost
        terminated = walker_task.unhealthy(float(obs[0]), float(obs[1]))
        if self.render_mode == "human":
            self.render()
        info = {"x_position": float(self.data.qpos[0]), "x_velocity": forward_velocity, "reward_ctrl": -ctrl_cost}
        return obs, reward, terminated, False, info

    def extra_state(self) -> dict:
        return {"model_file": os.path.basename(self.fullpath)}

    def load_extra_state(self, state: dict) -> None:
        # Checkpoints from before the model file was recorded ran on v5's model: a run goes on
        # in the physics it began in, or not at all.
        began_on = state.get("model_file", "walker2d_v5.xml")
        simulating = os.path.basename(self.fullpath)
        if began_on != simulating:
            raise RuntimeError(
                f"this walker2d run began on gymnasium's {began_on} model and this mbexplore simulates "
                f"{simulating} ({WALKER_MODEL_FILE} is the thesis's Walker2d-v2: right foot friction 0.9); "
                "finish it with the mbexplore that started it, or start it again"
            )


# ----------------------------------------------------------------- reacher


def _remove(spec: mujoco.MjSpec, element) -> None:
    """Delete a body or geom from a spec (``MjSpec.delete`` since MuJoCo 4; before, per element)."""
    if hasattr(spec, "delete"):
        spec.delete(element)
    elif isinstance(element, mujoco.MjsBody):
        spec.detach_body(element)
    else:
        element.delete()


# PETS reacher3d's arm differs from the Pusher's in its mass (every geom at
# MuJoCo's default density, not the Pusher's 300), its forearm (0.321 m, not
# 0.291) and its hand: a short wrist-roll capsule and a palm with two
# two-segment fingers instead of the Pusher's gripper bar and tip spheres.
# Masses and inertias follow from these geoms (inertiafromgeom).
REACHER_GEOM_DENSITY = 1000.0
REACHER_FRICTION = (0.5, 0.1, 0.1)
REACHER_FOREARM = (0.0, 0.0, 0.0, 0.321, 0.0, 0.0)  # "fa" capsule, from-to
REACHER_WRIST_ROLL = ((-0.02, 0.0, 0.0, 0.02, 0.0, 0.0), 0.01)  # capsule from-to, radius
REACHER_PALM = ((0.05, 0.0, -0.02, 0.05, 0.0, 0.02), 0.05)
# Each finger: (name, body position on the palm, first segment's end, tip segment's end), radius 0.01.
REACHER_FINGERS = (
    ("r_gripper_l_finger", (0.07691, 0.03, 0.0), (0.09137, 0.00495, 0.0), (0.09137, 0.0, 0.0)),
    ("r_gripper_r_finger", (0.07691, -0.03, 0.0), (0.09137, -0.00495, 0.0), (0.09137, 0.0, 0.0)),
)
REACHER_FINGER_RADIUS = 0.01


def _capsule(body, fromto, radius: float, name: str = ""):
    return body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=list(fromto), size=[radius, 0, 0])


def _pets_hand(spec: mujoco.MjSpec) -> None:
    """Replace the Pusher's gripper on the wrist-roll link by reacher3d's palm and fingers."""
    wrist = spec.body("r_wrist_roll_link")
    _remove(spec, spec.body("tips_arm"))
    for geom in list(wrist.geoms):
        _remove(spec, geom)
    _capsule(wrist, REACHER_WRIST_ROLL[0], REACHER_WRIST_ROLL[1], name="wr")
    palm = wrist.add_body(name="r_gripper_palm_link", pos=[0, 0, 0])
    _capsule(palm, REACHER_PALM[0], REACHER_PALM[1], name="pl")
    for name, pos, first_end, tip_end in REACHER_FINGERS:
        finger = palm.add_body(name=f"{name}_link", pos=list(pos))
        _capsule(finger, (0, 0, 0, *first_end), REACHER_FINGER_RADIUS)
        tip = finger.add_body(name=f"{name}_tip_link", pos=list(first_end))
        _capsule(tip, (0, 0, 0, *tip_end), REACHER_FINGER_RADIUS)


def build_reacher_model(pusher_xml: str) -> mujoco.MjModel:
    """The 7-DOF reacher, derived from gymnasium's Pusher arm with MjSpec.

    The arm is the Pusher's (same links and joint axes), made the PETS
    ``reacher3d`` arm that the thesis ran: shoulder at y = -0.188, its joint
    ranges, damping and +-20 torque motors, RK4 integration, its link
    geometry and density (hence masses and inertias, see the constants above);
    the table, the object and the Pusher's goal are removed; the goal is a
    mocap sphere (no collision, no dynamics) and the end effector a site
    0.16828 m along the wrist (the point PETS's forward kinematics reaches).
    The kinematic constants live in :mod:`mbexplore.tasks.reacher`, which the
    torch forward kinematics share.
    """
    spec = mujoco.MjSpec.from_file(pusher_xml)
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    _remove(spec, spec.geom("table"))
    _remove(spec, spec.body("object"))
    _remove(spec, spec.body("goal"))
    spec.geom("fa").fromto = list(REACHER_FOREARM)
    _pets_hand(spec)
    for body in spec.worldbody.find_all(mujoco.mjtObj.mjOBJ_BODY):
        for geom in body.geoms:
            geom.density = REACHER_GEOM_DENSITY
            geom.friction = list(REACHER_FRICTION)
    spec.body(reacher_task.LINK_NAMES[0]).pos = list(reacher_task.SHOULDER_POS)
    for name, (lo, hi), damping in zip(reacher_task.JOINT_NAMES, reacher_task.JOINT_RANGES, reacher_task.JOINT_DAMPING):
        joint = spec.joint(name)
        if lo is None:
            joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        else:
            joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
            joint.range = [lo, hi]
        if np.ndim(joint.damping) == 0:  # a number before MuJoCo 4, a vector since
            joint.damping = damping
        else:
            joint.damping[0] = damping
    for actuator in spec.actuators:
        actuator.ctrlrange = [-reacher_task.MAX_TORQUE, reacher_task.MAX_TORQUE]
    spec.body(reacher_task.LINK_NAMES[-1]).add_site(
        name="end_effector", pos=list(reacher_task.EE_OFFSET), size=[0.02, 0.02, 0.02], rgba=[0.2, 0.8, 0.2, 1]
    )
    goal = spec.worldbody.add_body(name="goal", mocap=True, pos=list(reacher_task.GOAL_MEAN))
    goal.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.035, 0, 0], rgba=[0.9, 0.2, 0.2, 1],
                  contype=0, conaffinity=0)
    return spec.compile()


class Reacher3DEnv(MujocoEnv):
    """A 7-DOF arm reaching a random 3-D goal (PETS reacher3d; thesis 4.5.4).

    Observation (17): ``[joint angles (7), goal (3), joint velocities (7)]``.
    Reward ``-||goal - ee||^2 - 0.01 ||a||^2``, with ``ee`` MuJoCo's position of
    the end-effector site after the step. Never terminates. Reset: arm at rest
    at zero angles, a new goal ``GOAL_MEAN + N(0, 0.1^2 I)`` drawn from ``np_random``.
    Control step: 2 substeps of 0.01 s.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 50}

    def __init__(self, **kwargs):
        self.goal = np.asarray(reacher_task.GOAL_MEAN, dtype=np.float64)
        kwargs.setdefault("default_camera_config", {"distance": 2.0, "elevation": -35.0, "azimuth": 135.0,
                                                    "lookat": np.array([0.2, 0.1, -0.1])})
        # The path names the asset the model is derived from (see _initialize_simulation).
        super().__init__("pusher_v5.xml", 2, observation_space=_float32_box(17), **kwargs)
        self._ee_site = self.model.site("end_effector").id
        self._goal_mocap = self.model.body("goal").mocapid[0]

    def _initialize_simulation(self):
        model = build_reacher_model(self.fullpath)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.goal, self.data.qvel]).astype(np.float32)

    def end_effector(self) -> np.ndarray:
        """MuJoCo's end-effector position (3,) for the current qpos."""
        mujoco.mj_kinematics(self.model, self.data)  # mj_step leaves the pre-step kinematics
        return self.data.site_xpos[self._ee_site].copy()

    def step(self, action):
        self.do_simulation(action, self.frame_skip)
        ee = self.end_effector()
        distance_cost = float(np.sum(np.square(self.goal - ee)))
        ctrl_cost = _control_cost(action, 0.01)
        if self.render_mode == "human":
            self.render()
        info = {"end_effector": ee, "reward_dist": -distance_cost, "reward_ctrl": -ctrl_cost}
        return self._get_obs(), -distance_cost - ctrl_cost, False, False, info

    def reset_model(self) -> np.ndarray:
        self.goal = np.asarray(reacher_task.GOAL_MEAN) + reacher_task.GOAL_STD * self.np_random.standard_normal(3)
        self.data.mocap_pos[self._goal_mocap] = self.goal
        self.set_state(self.init_qpos, self.init_qvel)
        return self._get_obs()

    def extra_state(self) -> dict:
        return {"goal": self.goal.copy()}

    def load_extra_state(self, state: dict) -> None:
        self.goal = np.asarray(state["goal"], dtype=np.float64).copy()
