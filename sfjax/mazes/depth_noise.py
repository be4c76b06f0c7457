"""A Kinect-like depth noise model for the paper's "real" maps (Map6/Map7, Section VI).

Applied to clean z-depth images (metres, 0 = no return). Each effect follows the Kinect v1
literature (Khoshelham & Elberink 2012; Nguyen, Izadi & Lovell 2012):

* range limits: no return nearer than ``min_range`` or farther than ``max_range``;
* axial noise growing with distance: sigma(z) = a + b (z - z0)^2 (Nguyen et al. fit);
* missing returns at grazing angles (incidence beyond ``grazing_deg``) and, with probability
  ``edge_drop``, at depth discontinuities (the IR pattern is shadowed / smeared at edges);
* quantisation: depth is measured through disparity in 1/8 pixel steps, so steps grow as z^2.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class KinectConfig:
    min_range: float = 0.5
    max_range: float = 4.5
    sigma_a: float = 0.0012
    sigma_b: float = 0.0019
    sigma_z0: float = 0.4
    grazing_deg: float = 78.0
    edge_threshold: float = 0.1  # m of depth jump to a 4-neighbour that marks an edge
    edge_drop: float = 0.5
    focal_px: float = 580.0  # native 640x480 focal length (disparity is measured there)
    baseline: float = 0.075  # m, IR projector to camera
    disparity_step: float = 1 / 8  # px


def kinect(rng, depth, cos_incidence, cfg: KinectConfig = KinectConfig()):
    """Noisy depth [H, W] from clean depth [H, W] and |cos| of the incidence angle [H, W]."""
    k_noise, k_edge = jax.random.split(rng)
    valid = (depth >= cfg.min_range) & (depth <= cfg.max_range)
    valid &= cos_incidence >= np.cos(np.deg2rad(cfg.grazing_deg))
    pad = jnp.pad(depth, 1, mode="edge")
    jump = jnp.max(
        jnp.stack(
            [
                jnp.abs(pad[1:-1, :-2] - depth),
                jnp.abs(pad[1:-1, 2:] - depth),
                jnp.abs(pad[:-2, 1:-1] - depth),
                jnp.abs(pad[2:, 1:-1] - depth),
            ]
        ),
        0,
    )
    edge = jump > cfg.edge_threshold
    valid &= ~(edge & (jax.random.uniform(k_edge, depth.shape) < cfg.edge_drop))
    sigma = cfg.sigma_a + cfg.sigma_b * (depth - cfg.sigma_z0) ** 2
    z = depth + sigma * jax.random.normal(k_noise, depth.shape)
    fb = cfg.focal_px * cfg.baseline
    disparity = jnp.round(fb / jnp.maximum(z, 1e-3) / cfg.disparity_step) * cfg.disparity_step
    z = fb / jnp.maximum(disparity, cfg.disparity_step)
    return jnp.where(valid, z, 0.0).astype(jnp.float32)
