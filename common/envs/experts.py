"""The scripted experts of the seven tasks and the Fetch tasks: pure controller logic, no environment of their own.

``common.envs.TaskEnv.expert_action`` runs them (the oracle tests' expert rollouts, demos):

  * Meta-World: the benchmark's own ``Sawyer…V3Policy`` for the task (:class:`MetaWorldExpert`),
    from the env's full 39-d observation;
  * Franka Kitchen: :class:`KitchenExpert`, a damped-least-squares IK controller with a phase
    machine per task, from the privileged simulator state (MuJoCo ``model``/``data``).  It is
    stateful: call ``action()`` once per step, in order, and ``reset()`` with the env.

MuJoCo and Meta-World load on first use, as in ``common.envs``.
"""

from __future__ import annotations

import warnings

import numpy as np

# ----------------------------------------------------------------------------- Meta-World

class NoExpert(LookupError):
    """A task without a scripted expert."""


class MetaWorldExpert:
    """Meta-World's scripted ``Sawyer…V3Policy`` for ``task`` (its env name, "button-press-v3";
    "button-press" means the same), from ``metaworld.policies.ENV_POLICY_MAP``; its action clipped
    to the env's bounds."""

    def __init__(self, task: str, action_low: np.ndarray, action_high: np.ndarray):
        from metaworld.policies import ENV_POLICY_MAP

        env_name = task if task.endswith("-v3") else f"{task}-v3"
        if env_name not in ENV_POLICY_MAP:
            raise NoExpert(f"Meta-World has no scripted policy for {env_name!r}")
        self.policy = ENV_POLICY_MAP[env_name]()
        self.action_low, self.action_high = action_low, action_high

    def action(self, obs: np.ndarray) -> np.ndarray:
        """The action for the env's full 39-d observation ``obs`` of the current state."""
        with warnings.catch_warnings():   # "Constant(s) may be too high": the env clips anyway
            warnings.simplefilter("ignore", UserWarning)
            action = self.policy.get_action(np.asarray(obs, np.float64))
        return np.clip(np.asarray(action, np.float32), self.action_low, self.action_high)


# ----------------------------------------------------------------------------- Franka Kitchen


def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _roty(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class KitchenExpert:
    """A scripted Cartesian controller for the three Kitchen tasks: damped-least-squares IK on
    the ``end_effector`` site (position + orientation, joint-limit aware, posture in the null
    space), turned into the env's joint-velocity action, driven by a small phase machine per
    task. It reads the privileged simulator state (site and joint positions), not ``obs``.

    microwave:    pre-grasp in front of the handle (along the door normal) → approach → close
                  the fingers on the bar → pull the handle along the door's arc to ~−0.85 rad →
                  hold; re-grasps if the handle slips out.
    light-switch: fingers closed, to the right of the lever → push it along its arc to the left
                  until −0.6 (goal −0.69) → hold.
    top-burner:   pre-grasp in front of knob 4 → approach (fingertips just short of the knob
                  disk) → grasp the bar → turn the wrist about the knob axis to ~−0.95 → hold.
    """

    # gripper pointing +y (into the kitchen), fingers opening along world x, palm "up" = +z
    R0 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    OPEN, CLOSE = 1.0, -1.0
    Y = np.array([0.0, 1.0, 0.0])

    def __init__(self, model, data, task: str):
        self.m, self.d, self.task = model, data, task
        self.ee = model.site("end_effector").id
        self.lo, self.hi = model.jnt_range[:7, 0].copy(), model.jnt_range[:7, 1].copy()
        self.qrest = np.array([0.15, -1.45, 1.85, -2.3, 0.3, 1.0, 1.6])
        self.reset()

    def reset(self) -> None:
        self.phase, self.t, self.t_phase = "reach", 0, 0
        self.integral = np.zeros(3)
        self.s = 0.0
        self.grasp_offset = np.zeros(3)
        self.grasp_rot = self.R0
        self.grasp_q = 0.0

    def _goto(self, phase: str) -> None:
        self.phase, self.t_phase = phase, self.t

    def _cartesian(self, target: np.ndarray, rot: np.ndarray, grip: float, vmax: float = 0.6):
        """Joint-velocity action moving the end effector towards (target, rot)."""
        import mujoco

        m, d = self.m, self.d
        ee = d.site_xpos[self.ee]
        R = d.site_xmat[self.ee].reshape(3, 3)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, self.ee)
        J = np.vstack([jp[:, :7], jr[:, :7]])
        err = target - ee
        if np.linalg.norm(err) < 0.05:   # integral action against the position servo's sag
            self.integral = np.clip(self.integral + 0.3 * err, -0.05, 0.05)
        v = 10.0 * (err + self.integral)
        speed = np.linalg.norm(v)
        if speed > vmax:
            v *= vmax / speed
        w = 3.0 * 0.5 * sum(np.cross(R[:, i], rot[:, i]) for i in range(3))
        x = np.concatenate([v, w])
        q = d.qpos[:7]
        weight = np.ones(7)
        for _ in range(4):   # drop joints that sit on a limit and would be pushed past it
            Jw = J * weight
            Jp = Jw.T @ np.linalg.inv(Jw @ Jw.T + 0.05 ** 2 * np.eye(6))
            qd = Jp @ x + (np.eye(7) - Jp @ Jw) @ (1.0 * (self.qrest - q)) * weight
            blocked = ((q < self.lo + 0.03) & (qd < 0)) | ((q > self.hi - 0.03) & (qd > 0))
            if not blocked.any() or not weight[blocked].any():
                break
            weight[blocked] = 0.0
        qd = qd * weight
        peak = np.abs(qd).max()
        if peak > 1.0:
            qd = qd / peak
        action = np.empty(9)
        action[:7], action[7:] = qd, grip
        return np.clip(action, -1.0, 1.0), float(np.linalg.norm(err))

    def action(self) -> np.ndarray:
        self.t += 1
        return {"microwave": self._microwave, "light-switch": self._light,
                "top-burner": self._knob}[self.task]().astype(np.float32)

    def _microwave(self) -> np.ndarray:
        d = self.d
        ee = d.site_xpos[self.ee].copy()
        h = d.site("microhandle_site").xpos.copy()
        hinge = d.joint("microwave").xanchor.copy()
        q = float(d.qpos[22])
        yaw = 0.3 + q                          # the door's yaw (it is mounted at 0.3 rad)
        approach = _rotz(yaw) @ self.Y         # into the door, along its normal
        rot = _rotz(yaw) @ self.R0
        # The fingertips reach ~4 cm past the site: stopping 1 cm short of the bar's axis wraps
        # them round it without pushing the door shut.
        depth = -0.01
        if self.phase == "reach":
            a, err = self._cartesian(h - 0.12 * approach, rot, self.OPEN)
            if err < 0.005 or self.t - self.t_phase > 80:
                self._goto("approach")
                self.s = -0.12
        elif self.phase == "approach":
            a, err = self._cartesian(h + self.s * approach, rot, self.OPEN)
            lateral = (ee - h) - np.dot(ee - h, approach) * approach
            if np.linalg.norm(lateral) < 0.006:
                self.s = min(self.s + 0.01, depth)
            if (self.s >= depth and err < 0.008) or self.t - self.t_phase > 40:
                self._goto("grasp")
        elif self.phase == "grasp":
            a, _ = self._cartesian(h + depth * approach, rot, self.CLOSE)
            if self.t - self.t_phase > 6:
                self._goto("pull")
                self.grasp_offset, self.grasp_q = ee - h, q
                self.grasp_rot = d.site_xmat[self.ee].reshape(3, 3).copy()
        else:  # pull along the arc, leading the handle by 0.1 rad; hold once past −0.85
            turned = _rotz(q - self.grasp_q) @ self.grasp_offset
            if np.linalg.norm(ee - h - turned) > 0.06:
                self._goto("reach")
            lead = 0.1 if q > -0.85 else 0.0
            target = hinge + _rotz(-lead) @ (h - hinge) + _rotz(-lead) @ turned
            a, _ = self._cartesian(target, self.grasp_rot, self.CLOSE, vmax=0.3)
        return a

    def _light(self) -> np.ndarray:
        d = self.d
        ee = d.site_xpos[self.ee].copy()
        tip = d.site("light_site").xpos.copy()
        pivot = d.joint("light_switch").xanchor.copy()
        # beside the lever (works for 0.05–0.07 to the right) and 3 cm short of its tip, so the
        # fingertips touch only its side: no nudge towards "off" before the push
        side = np.array([0.06, -0.03, 0.0])
        if self.phase == "reach":
            a, err = self._cartesian(tip + side - 0.12 * self.Y, self.R0, self.CLOSE)
            if err < 0.005 or self.t - self.t_phase > 80:
                self._goto("approach")
        elif self.phase == "approach":
            a, err = self._cartesian(tip + side, self.R0, self.CLOSE)
            if err < 0.01 or self.t - self.t_phase > 40:
                self._goto("push")
        elif self.phase == "push":
            a, _ = self._cartesian(pivot + _rotz(-0.3) @ (ee - pivot), self.R0, self.CLOSE)
            if d.qpos[17] < -0.6:
                self._goto("hold")
                self.hold = ee
        else:
            a, _ = self._cartesian(self.hold, self.R0, self.CLOSE)
        return a

    def _knob(self) -> np.ndarray:
        d = self.d
        ee = d.site_xpos[self.ee].copy()
        knob = d.site("knob4_site").xpos.copy()
        qk = float(d.qpos[15])
        depth = -0.03        # the fingertips reach 4 cm past the site: stop short of the disk
        if self.phase == "reach":
            a, err = self._cartesian(knob - 0.1 * self.Y, self.R0, self.OPEN)
            if err < 0.005 or self.t - self.t_phase > 80:
                self._goto("approach")
                self.s = -0.1
        elif self.phase == "approach":
            a, err = self._cartesian(knob + self.s * self.Y, self.R0, self.OPEN)
            lateral = (ee - knob) - np.dot(ee - knob, self.Y) * self.Y
            if np.linalg.norm(lateral) < 0.005:
                self.s = min(self.s + 0.01, depth)
            if (self.s >= depth and err < 0.008) or self.t - self.t_phase > 40:
                self._goto("grasp")
        elif self.phase == "grasp":
            a, _ = self._cartesian(knob + depth * self.Y, self.R0, self.CLOSE)
            if self.t - self.t_phase > 6:
                self._goto("turn")
        else:
            # The knob turns negative about −y, i.e. positive about +y: lead it by 0.2 rad,
            # never past 0.95 rad (goal 0.92).
            angle = min(-qk + 0.2, 0.95)
            a, _ = self._cartesian(knob + depth * self.Y, _roty(angle) @ self.R0, self.CLOSE)
        return a


# ----------------------------------------------------------------------------- Gymnasium-Robotics Fetch


class FetchExpert:
    """A scripted controller for the Fetch tasks, from the GoalEnv's own observation dict
    (``observation[0:3]`` the gripper, ``[3:6]`` the object; ``desired_goal``). A Fetch action moves the
    gripper by up to 5 cm per step along each axis (action[:3] × 0.05) and opens (+1) or closes (−1)
    the fingers (action[3]). It is stateful (a phase per episode): ``reset()`` with the env.

      * reach: straight to the goal;
      * push, slide: up, over the point behind the object (on its far side from the goal), down to
        the object's height, then through it toward the goal (the fingers are blocked in these tasks).
        Rising first (at full speed, a couple of steps) moves the gripper away from the object, so a
        few gripper-decided pairs of its approach prefer the earlier frame;
      * pick-and-place: above the object with the fingers open, down, close, then to the goal.
    """

    GAIN = 10.0          # action per metre of error (saturates at 10 cm)
    BEHIND = 0.06        # m behind the object's centre where a push starts
    ABOVE = 0.06         # m above the object while moving over it

    def __init__(self, task: str):
        if task not in ("reach", "push", "slide", "pick-and-place"):
            raise NoExpert(f"no scripted Fetch controller for {task!r}")
        self.task = task
        self.phase = 0
        self.closing = 0

    def reset(self) -> None:
        self.phase, self.closing = 0, 0

    def _toward(self, grip: np.ndarray, target: np.ndarray, fingers: float) -> np.ndarray:
        return np.clip(np.append(self.GAIN * (target - grip), fingers), -1.0, 1.0).astype(np.float32)

    def action(self, obs: dict) -> np.ndarray:
        o, goal = np.asarray(obs["observation"], np.float64), np.asarray(obs["desired_goal"], np.float64)
        grip = o[0:3]
        if self.task == "reach":
            return self._toward(grip, goal, 0.0)
        obj = o[3:6]
        if self.task == "pick-and-place":
            if self.phase == 0:                           # over the object, fingers open
                target = obj + [0.0, 0.0, self.ABOVE]
                if np.linalg.norm(grip[:2] - obj[:2]) < 0.01:
                    self.phase = 1
                return self._toward(grip, target, 1.0)
            if self.phase == 1:                           # down to it
                if abs(grip[2] - obj[2]) < 0.01:
                    self.phase = 2
                return self._toward(grip, obj, 1.0)
            if self.phase == 2:                           # close the fingers for a few steps
                self.closing += 1
                if self.closing >= 4:
                    self.phase = 3
                return self._toward(grip, obj, -1.0)
            return self._toward(grip, goal, -1.0)         # carry it to the goal
        # push, slide
        to_goal = goal[:2] - obj[:2]
        direction = to_goal / max(float(np.linalg.norm(to_goal)), 1e-6)
        behind = np.append(obj[:2] - self.BEHIND * direction, obj[2])
        if self.phase == 0:                               # up first: never sweep through the object
            if grip[2] > obj[2] + self.ABOVE - 0.01:
                self.phase = 1
            return np.array([0.0, 0.0, 1.0, 0.0], np.float32)      # at full speed: few frames moving away
        if self.phase == 1:                               # over the point behind the object
            if np.linalg.norm(grip[:2] - behind[:2]) < 0.015:
                self.phase = 2
            return self._toward(grip, behind + [0.0, 0.0, self.ABOVE], 0.0)
        if self.phase == 2:                               # down beside it
            if abs(grip[2] - obj[2]) < 0.01:
                self.phase = 3
            return self._toward(grip, behind, 0.0)
        # push: keep the gripper's offset behind the object and move it so the object ends on the goal
        rel = obj[:2] - grip[:2]
        ahead = float(np.dot(rel, direction))             # how far the object is ahead of the gripper
        lateral = rel - ahead * direction
        if ahead < 0.01 or np.linalg.norm(lateral) > 0.03:  # slipped off the line: start over from behind
            self.phase = 0
        target = np.append(goal[:2] - ahead * direction + lateral, obj[2])
        return self._toward(grip, target, 0.0)
