"""``make_env``: a live ``MazeEnv``, or an ``ImageBankEnv`` where the config asks for an image bank.

Its own module because it names both envs (``image_bank`` builds on ``env``)."""

from __future__ import annotations

from sfjax.mazes import layout as layout_lib
from sfjax.mazes.env import MazeEnv, make_config
from sfjax.mazes.image_bank import ImageBankEnv


def make_env(name_or_path, **overrides) -> MazeEnv:
    """``make_env("map3", obs="rgb", renderer="mjx_ray", substeps=5, ...)``.

    ``name_or_path``: a registered layout (``sfjax.mazes.registered()``), a layout file, or a Layout.
    Bad keys or values raise ValueError naming the key and the valid choices, before any compile.
    With ``image_bank=M > 0`` the result is an ``image_bank.ImageBankEnv`` (same interface) whose
    bank of M frames per (cell, heading) is recorded here, from this config's live env.
    """
    lay = layout_lib.load(name_or_path)
    cfg = make_config(lay, **overrides)
    if cfg.image_bank > 0:
        return ImageBankEnv(lay, cfg)
    return MazeEnv(lay, cfg)
