"""Bring your own task — a complete worked example: a small MuJoCo env of your own, with its two hooks.

    make up PROFILE=smoke ARGS='env.task=user env.entry_point=examples.point_reach:PointReachEnv \
        env.episode_steps=100 env.camera=top env.goal="Move the blue ball onto the green pad." \
        env.success=examples.point_reach:success env.truth=examples.point_reach:truth'

A blue ball rolls on a square table (two slide joints, two motors: the 2-d action pushes it, in
[-1, 1]); a green pad lies somewhere on the table. Each episode draws the ball's and the pad's
places anew. The goal: the ball on the pad. The env is an ordinary ``gymnasium.Env`` (nothing in it
knows this project), so the same file works with any other library:

    obs, info = PointReachEnv().reset(seed=0)

  * observation (6-d): ball x, y, its velocity x, y, the pad's x, y (metres, m/s);
  * reward: −(ball-to-pad distance), the env's own dense reward (the run's sparse one comes from
    ``success``); it never ends an episode itself (the run truncates at env.episode_steps);
  * ``success(env, obs, info)``: the ball's centre within the pad (3 cm);
  * ``truth(env, obs, info)``: (ball-to-pad distance, 0) — the oracle's (obj_to_goal, grip_to_obj);
    the ball is both what moves and what must reach the goal, so there is no separate gripper distance;
  * images: the run draws the MuJoCo model itself (env.camera=top: straight down at the table). A
    red sphere marks the pad's centre, as Meta-World's goal orbs do, and is a *site*: the run hides
    every site. The pad is a geom, so the VLM sees it.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

XML = """
<mujoco model="point_reach">
  <option timestep="0.01"/>
  <visual><global offwidth="512" offheight="512"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".85 .85 .85" rgb2=".75 .75 .75" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" diffuse=".9 .9 .9"/>
    <camera name="top" pos="0 0 1.1" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="table" type="plane" size=".35 .35 .01" material="grid"/>
    <geom name="wall_n" type="box" pos="0 .36 .02" size=".37 .01 .02" rgba=".4 .3 .2 1"/>
    <geom name="wall_s" type="box" pos="0 -.36 .02" size=".37 .01 .02" rgba=".4 .3 .2 1"/>
    <geom name="wall_e" type="box" pos=".36 0 .02" size=".01 .37 .02" rgba=".4 .3 .2 1"/>
    <geom name="wall_w" type="box" pos="-.36 0 .02" size=".01 .37 .02" rgba=".4 .3 .2 1"/>
    <body name="pad" pos=".15 .15 0">
      <geom name="pad" type="cylinder" size=".05 .002" rgba=".1 .8 .2 1" contype="0" conaffinity="0"/>
      <site name="goal_marker" type="sphere" size=".015" pos="0 0 .02" rgba="1 0 0 1"/>
    </body>
    <body name="ball" pos="0 0 .03">
      <joint name="x" type="slide" axis="1 0 0" damping="2" limited="true" range="-.32 .32"/>
      <joint name="y" type="slide" axis="0 1 0" damping="2" limited="true" range="-.32 .32"/>
      <geom name="ball" type="sphere" size=".03" rgba=".15 .3 .9 1" mass=".2"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="1" ctrlrange="-1 1"/>
    <motor joint="y" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""

PAD_RADIUS = 0.03      # success: the ball's centre this close to the pad's centre
FRAME_SKIP = 5         # MuJoCo steps per env step (0.05 s)


class PointReachEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, size: int = 240):
        import mujoco

        self.model = mujoco.MjModel.from_xml_string(XML)
        self.data = mujoco.MjData(self.model)
        self.render_mode, self.size = render_mode, size
        self._pad = self.model.body("pad").id
        self._renderer = None
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[:2], self.data.qvel[:2], self.model.body_pos[self._pad][:2]])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import mujoco

        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        ball, pad = self.np_random.uniform(-0.25, 0.25, 2), self.np_random.uniform(-0.25, 0.25, 2)
        while np.linalg.norm(ball - pad) < 0.15:                 # start away from the pad
            pad = self.np_random.uniform(-0.25, 0.25, 2)
        self.data.qpos[:2] = ball
        self.model.body_pos[self._pad][:2] = pad
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), {"distance": distance(self._obs())}

    def step(self, action):
        import mujoco

        self.data.ctrl[:] = np.clip(action, -1.0, 1.0)
        mujoco.mj_step(self.model, self.data, nstep=FRAME_SKIP)
        obs = self._obs()
        d = distance(obs)
        return obs, -d, False, False, {"distance": d}

    def render(self):
        """An RGB image from the top camera (markers shown: the run draws its own, without them)."""
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
        self._renderer.update_scene(self.data, camera="top")
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def distance(obs: np.ndarray) -> float:
    """The ball's centre to the pad's centre, from the observation."""
    return float(np.linalg.norm(obs[0:2] - obs[4:6]))


# ----------------------------------------------------------------------------- the hooks (env.success, env.truth)


def success(env, obs, info) -> bool:
    """env.success=examples.point_reach:success — the goal test: the sparse reward is 1 while it holds."""
    return distance(obs) < PAD_RADIUS


def truth(env, obs, info) -> tuple[float, float]:
    """env.truth=examples.point_reach:truth — (obj_to_goal, grip_to_obj) for the oracle."""
    return distance(obs), 0.0
