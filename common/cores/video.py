"""One evaluation episode as a video, with the step's Φ and reward drawn beside the frame.

``record_video(cfg, pi, stem)`` plays evaluation episode 0 again (the same seeded reset, the deterministic
policy: the episode the evaluation's first row reports) in an env of its own that renders at the run's image
size — the evaluation's own env never renders, so its figures are untouched. ``EpisodeVideo`` is that
episode's ``on_step`` hook (common/cores/evaluator.py): it keeps each frame, the sparse reward r and the
potential Φ of that frame, and ``write(stem)`` encodes them — MP4 through imageio's ffmpeg plugin (``imageio-ffmpeg``),
or a GIF through Pillow where no MP4 encoder is installed. Each video frame is the rendered image (scaled up
to at least ``MIN_SIDE`` pixels) beside a strip chart of Φ (green) and r (red) so far.

Φ is the run's: ``pbrs-truth``'s Φ = λ·p(s) from the step's truth; a learned potential (vlm-pbrs, rl-vlm-f)
from r_ψ's latest checkpoint in the run's folder (``checkpoints/potential.pt``) on the rendered frame, as
the learner computes it; none for sparse and dense (the chart shows r only).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("video")

MIN_SIDE = 256         # pixels: a 48 px render is scaled up by whole multiples to at least this
CHART_W = 256
FPS = 30
PHI_RGB, REWARD_RGB, AXIS_RGB = (44, 160, 44), (214, 39, 40), (120, 120, 120)


def _potential(cfg):
    """A function frame (H, W, 3) → Φ, or None (what Φ is depends on the method; module docstring)."""
    import torch

    if cfg.method.potential_scale == "truth":
        from common.algo.pbrs import TruthPotential

        phi = TruthPotential(cfg.potential.lam, cfg.potential.truth_scale)
        return ("truth", lambda frame, truth: float(phi(np.asarray([[truth["obj_to_goal"], truth["grip_to_obj"]]]))[0]))
    if not cfg.uses_labels:
        return None
    ckpt = cfg.files.potential_checkpoint
    if not ckpt.exists():
        return None
    from common.cores.learner import potential_from_state
    from common.durable import read_checked

    state = read_checked(ckpt, lambda p: torch.load(p, map_location="cpu", weights_only=False), "r_ψ's checkpoint")
    pot = potential_from_state(state["model"], cfg, "cpu")     # Φ = λσ(r_ψ) as the learner computes it
    return ("r_ψ v%d" % state["version"], lambda frame, truth: float(pot(frame[None])[0]))


TB_TAG = "eval/video"
TB_EVERY, TB_SHRINK = 2, 2      # TensorBoard's copy: every 2nd frame at half size (an animated GIF of a few MB)


def tensorboard_video(frames: list[np.ndarray], folder: Path, step: int, tag: str = TB_TAG) -> None:
    """``frames`` (uint8 RGB) as an animated GIF under ``tag`` at ``step`` in an event file of ``folder``:
    TensorBoard's Images tab plays it. (torch's ``add_video`` encodes through moviepy, which this project
    does not need; the summary it writes is this one.)"""
    import io

    from PIL import Image
    from tensorboard.compat.proto.summary_pb2 import Summary
    from torch.utils.tensorboard import SummaryWriter

    small = [Image.fromarray(f[::TB_SHRINK, ::TB_SHRINK]) for f in frames[::TB_EVERY]]
    buf = io.BytesIO()
    small[0].save(buf, format="GIF", save_all=True, append_images=small[1:], duration=1000 * TB_EVERY // FPS, loop=0)
    w, h = small[0].size
    image = Summary.Image(height=h, width=w, colorspace=3, encoded_image_string=buf.getvalue())
    writer = SummaryWriter(str(folder))
    try:
        writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
    finally:
        writer.close()


def record_video(cfg, pi, stem: Path, tensorboard: Path | None = None,
                 step: int = 0) -> tuple[Path, int, dict[str, float]]:
    """Evaluation episode 0 of ``pi`` drawn to ``stem``.mp4/.gif: the path, its frame count (one per env step of
    the episode) and the episode's figures. With ``tensorboard`` (a folder), also an animated GIF there at
    ``step`` (``tensorboard_video``)."""
    from common.cores.evaluator import EVAL_SEED_OFFSET, evaluate
    from common.envs import TaskEnv

    env = TaskEnv(cfg.task_spec(), image_size=cfg.env.image_size, seed=cfg.run.seed + EVAL_SEED_OFFSET,
                  render=True, step_images=False, observation=cfg.env.observation)
    try:
        video = EpisodeVideo(env, cfg)
        result, _ = evaluate(env, pi, 1, cfg.sac.gamma, cfg.run.seed, on_step=video.on_step)
        frames = video.composed() if video.frames else None      # drawn once, for the file and TensorBoard
        path = video.write(stem, frames)
        if tensorboard is not None:
            tensorboard_video(frames, tensorboard, step)
        return path, len(video.frames), result
    finally:
        env.close()


class EpisodeVideo:
    def __init__(self, env, cfg, episode: int = 0):
        self.env, self.cfg, self.episode = env, cfg, episode
        self.frames: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.phis: list[float] = []
        which = _potential(cfg)
        self.phi_name, self._phi = which if which is not None else (None, None)

    def on_step(self, i: int, t: int, step) -> None:
        """A frame per env step (the state it reached), none for the reset: as many frames as steps."""
        if i != self.episode or step is None:
            return
        frame = self.env.render()
        self.frames.append(frame)
        self.rewards.append(float(step.reward))
        if self._phi is not None:
            self.phis.append(self._phi(frame, step.truth))

    def composed(self) -> list[np.ndarray]:
        """Every frame beside its chart (uint8 RGB, all the same size)."""
        n = len(self.frames)
        h, w = self.frames[0].shape[:2]
        k = max(1, -(-MIN_SIDE // max(h, w)))
        side = h * k
        lam = max(self.cfg.potential.lam, 1e-9)
        out = []
        for t in range(n):
            big = np.repeat(np.repeat(self.frames[t], k, axis=0), k, axis=1)
            chart = np.full((side, CHART_W, 3), 255, np.uint8)
            chart[side - 1, :] = AXIS_RGB
            xs = (np.arange(t + 1) * (CHART_W - 1) / max(n - 1, 1)).astype(int)
            for values, scale, rgb in ((self.phis, lam, PHI_RGB), (self.rewards, 1.0, REWARD_RGB)):
                if not values:
                    continue
                v = np.nan_to_num(np.asarray(values[:t + 1], float), nan=0.0)
                ys = (side - 2 - np.clip(v / scale, 0, 1) * (side - 4)).astype(int)
                for dy in (0, 1):
                    chart[np.clip(ys + dy, 0, side - 1), xs] = rgb
            out.append(np.concatenate([big, chart], axis=1))
        return out

    def write(self, stem: Path, frames: list[np.ndarray] | None = None) -> Path:
        """Encode to ``stem``.mp4 (or .gif); the path written. ``frames``: ``composed()``'s, when the caller
        has them already. Raises if no frame was recorded."""
        import imageio.v2 as imageio

        if not self.frames:
            raise ValueError("no frames recorded: was episode 0 evaluated, and the env made with render=True?")
        frames = self.composed() if frames is None else frames
        Path(stem).parent.mkdir(parents=True, exist_ok=True)
        try:
            import imageio_ffmpeg  # noqa: F401 — the MP4 encoder

            path = Path(f"{stem}.mp4")
            imageio.mimwrite(path, frames, fps=FPS, macro_block_size=1)
        except ImportError:
            path = Path(f"{stem}.gif")
            imageio.mimwrite(path, frames, duration=1000 / FPS, loop=0)
        log.info("video of evaluation episode %d: %d frames, %s", self.episode, len(frames), path)
        return path
