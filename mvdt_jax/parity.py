"""Parity of a point list (docs/ALGORITHM.md §3.1).

"physical" is a camera image as an image library reads it (x to the right, rows growing downwards,
looking out along the boresight): a proper rotation of the sky, taken as it is. "mirrored" is its mirror
image (the contest2019 maps), flipped once on input. "auto" tries both and keeps, per map, the one that
verifies (``Solution.mirrored`` says which).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .camera import PARITIES
from .result import Solution

MIRROR_FLIP = np.array([1.0, -1.0], np.float32)  # (x, y) -> (x, -y): the flip of a mirrored frame


def check_parity(parity: str) -> str:
    """``parity`` if it is one of :data:`~mvdt_jax.camera.PARITIES`, else a one-line ``ValueError``."""
    if parity not in PARITIES:
        raise ValueError(f"parity must be one of {', '.join(PARITIES)}, got {parity!r}")
    return parity


@jax.jit
def mark_mirrored(res: Solution) -> Solution:
    return res._replace(centre_xy=res.centre_xy * jnp.asarray(MIRROR_FLIP),
                        mirrored=jnp.ones_like(res.mirrored))


@jax.jit
def choose_parity(physical: Solution, mirrored: Solution) -> Solution:
    """Per map, the better of a physical and a mirrored identification of the same points: the one
    identified (improved mode's tests passed, or any label in faithful mode), then the one with more
    labelled points, then the smaller fit residual; the physical one on a tie. Shapes as
    :class:`~mvdt_jax.Solution` (``[B, ...]`` or one map)."""
    p_rms = jnp.where(jnp.isfinite(physical.rms_arcsec), physical.rms_arcsec, jnp.inf)
    m_rms = jnp.where(jnp.isfinite(mirrored.rms_arcsec), mirrored.rms_arcsec, jnp.inf)
    better = ((mirrored.identified & ~physical.identified)
              | ((mirrored.identified == physical.identified)
                 & ((mirrored.n_matched > physical.n_matched)
                    | ((mirrored.n_matched == physical.n_matched) & (m_rms < p_rms)))))

    def pick(p, m):
        sel = better.reshape(better.shape + (1,) * (p.ndim - better.ndim))
        return jnp.where(sel, m, p)
    return jax.tree_util.tree_map(pick, physical, mirrored)
