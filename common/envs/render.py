"""Headless MuJoCo rendering for every family: one ``mujoco.Renderer`` per env (EGL by default), closed
before MuJoCo's own exit hook, and the visible marker sites hidden (the paper's "green and red orbs")."""

from __future__ import annotations

import atexit
import weakref

# ----------------------------------------------------------------------------- rendering

_LIVE_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_EXIT_HOOK_REGISTERED = False


def _close_live_renderers() -> None:
    for r in list(_LIVE_RENDERERS):
        try:
            r.close()
        except Exception:  # noqa: BLE001 — best effort at interpreter exit
            pass


def _make_renderer(model, size: int, antialias: bool):
    """A mujoco.Renderer of size×size. Multisampling is a context property, so it is set on
    the model before the context is made."""
    import mujoco

    global _EXIT_HOOK_REGISTERED
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), size)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), size)
    if not antialias:
        model.vis.quality.offsamples = 0
    renderer = mujoco.Renderer(model, height=size, width=size)
    _LIVE_RENDERERS.add(renderer)
    if not _EXIT_HOOK_REGISTERED:
        # Registered after MuJoCo's EGL atexit (made with the first context) => runs before it.
        atexit.register(_close_live_renderers)
        _EXIT_HOOK_REGISTERED = True
    return renderer


def _hide_visible_sites(model) -> list[str]:
    """Make every site that the default visual options draw (groups 0–2, alpha > 0) invisible."""
    import mujoco

    hidden = []
    for i in range(model.nsite):
        if model.site_rgba[i, 3] > 0 and model.site_group[i] <= 2:
            model.site_rgba[i, 3] = 0.0
            hidden.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i))
    return hidden


