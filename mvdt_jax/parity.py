"""Parity of a point list (SPEC "Parity").

"physical" is a camera image as an image library reads it (x to the right, rows growing downwards,
looking out along the boresight): a proper rotation of the sky, taken as it is. "mirrored" is its mirror
image (the contest2019 maps), flipped once on input. "auto" tries both and keeps, per map, the one that
verifies (``Identification.mirrored`` says which).
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

if TYPE_CHECKING:
    from .identify import Identification

PARITIES = ("physical", "mirrored", "auto")
MIRROR_FLIP = np.array([1.0, -1.0], np.float32)  # (x, y) -> (x, -y): the flip of a mirrored frame


def resolve_parity(parity: str, y_down: bool | None = None) -> str:
    """The parity to use: ``parity`` checked, or the deprecated ``y_down`` mapped onto it."""
    if y_down is not None:
        warnings.warn("identify(y_down=...) is deprecated: y_down=True mirrored the frame, which is right "
                      "for the contest2019 maps only (camera images are physical, SPEC 'Parity'); pass "
                      "parity='mirrored' or parity='physical'", FutureWarning, stacklevel=3)
        parity = "mirrored" if y_down else "physical"
    if parity not in PARITIES:
        raise ValueError(f"parity must be one of {', '.join(PARITIES)}, got {parity!r}")
    return parity


@jax.jit
def mark_mirrored(res: Identification) -> Identification:
    return res._replace(centre_xy=res.centre_xy * jnp.asarray(MIRROR_FLIP),
                        mirrored=jnp.ones_like(res.mirrored))


@jax.jit
def choose_parity(physical: Identification, mirrored: Identification) -> Identification:
    """Per map, the better of a physical and a mirrored identification of the same points: the one
    identified (improved mode's tests passed, or any label in faithful mode), then the one with more
    labelled points, then the smaller fit residual; the physical one on a tie. Shapes as
    :class:`Identification` (``[B, ...]`` or one map)."""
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
